"""Offline H∞ design toolchain (the only package that imports control/slycot).

Modules
-------
lti          small numpy state-space toolkit: series/append, LFT, frequency response,
             H∞ norm (Bruinsma-Steinbuch), no python-control
weights      Wp, Wu, Wn, reference model M, disturbance model Gd (frozen dataclasses)
plant        the generalized plant of the paper's Eqs. 30-34 from numpy blocks
synthesis    γ iteration on the Glover-Doyle conditions, slycot sb10fd controller,
             verification (closed-loop poles + ab13dd norm)
discretize   Tustin (prewarped) / ZOH, discrete closed-loop check
pipeline     weights -> verified discrete controller -> artifact (control.artifact)
baselines    Glover-McFarlane loop shaping, S/KS mixed sensitivity, PID; spec dispatcher
evaluate     metrics of an artifact: linear loop, nominal nonlinear scenario, perturbed
             plants (engine.closedloop), control noise, disk margin
moi          TOML spec, minimax of normalized violations (seeded DE or local ES,
             parallel processes), report of every inequality
analysis     γ, closed-loop poles, loop-at-a-time and disk margins, singular-value plots
"""
