"""Offline H∞ design toolchain (the only package that imports control/slycot).

Modules, by layer (an import only goes down; import-linter checks it in ``make test``)
------------------------------------------------------------------------------------
analysis     γ, closed-loop poles, margins, linear step figures, singular-value plots
moi          the MOI search: scipy differential evolution over the unit cube of the
             variables, each generation designed, screened and evaluated as one batch
candidates   a point of the search designed: the spec's kind (2-DOF H∞ or a baseline)
spec         the TOML spec: variables, inequalities, [evaluation], [search]
evaluate     two-stage evaluation: linear metrics (registry), nonlinear figures of the
             batched engine over the nominal plant and the box (corners included)
baselines    Glover-McFarlane loop shaping, S/KS mixed sensitivity, PID
pipeline     weights -> verified discrete controller -> artifact (control.artifact)
limit        minimum-time settling bound under the input limit
loops        linear figures of the design loop: loop-at-a-time and disk margins, steps
lqi          a reference LQ servo (tests and benchmarks)
margins      margins of the loop the runtime closes (NDI, delay), box stability
synthesis    γ on a grid by the Glover-Doyle conditions, per independent block; the
             central controller (sb10fd where D11/D22 != 0); verification (closed-loop
             poles + ab13dd norm)
discretize   Tustin (prewarped) / ZOH, discrete closed-loop check
plant        the generalized plant of the paper's Eqs. 30-34 from numpy blocks
weights      Wp, Wu, Wn, reference model M, disturbance model Gd (frozen dataclasses)
lti          frequency responses, H∞ norm (Bruinsma-Steinbuch); StateSpace and the LFT
             come from trms_hil.linsys (shared with the runtime)
"""
