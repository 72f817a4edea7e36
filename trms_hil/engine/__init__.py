"""The offline closed-loop side: single runs on the plant harness and the batched engine.

Runtime code (``trms_hil.control``, ``links``, ``runtime``) never imports this package.
"""
