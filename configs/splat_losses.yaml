# Defaults of the regulariser terms of `ns-train mvsa-splatfacto`, read by
# mvsa_splat/splat/losses.py::load_loss_defaults. Each section fills one field of the model config
# (its class in LOSS_TERM_CONFIGS there: TermConfig, DepthTermConfig, DepthNormalTermConfig,
# ConfidenceConfig); what each key means is that class's field docstring, which
# `ns-train mvsa-splatfacto --help` prints. Every key is also a flag:
# --pipeline.model.<section>.<key>, e.g. --pipeline.model.depth.weight 0.5.

depth:
  kind: l1
  weight: 0.25
  start: 0
  ramp: 100
  edge_gamma: 10.0

normal:
  weight: 0.1
  start: 0
  ramp: 100

depth_normal:
  weight: 0.1
  start: 0
  ramp: 100
  temperature: 0.1

flatten:
  weight: 1.0
  start: 0
  ramp: 0

opacity:
  weight: 0.01
  start: 0
  ramp: 100

confidence:
  threshold: 0.0
  soft: true
