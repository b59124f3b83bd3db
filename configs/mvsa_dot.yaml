# MVSAnywhere "dot" model: the architecture of the official configs/models/mvsanywhere_dot_model.yaml
# (simple_cost_volume, resnet matching encoder, dinov2_vitb14, vit_encoder, dpt).
# Read by mvsa.build_model("dot") (mvsa.config.load_config). Every key is a field of
# mvsa.config.MVSAConfig (vit: VitConfig); what it means is that field's docstring.
kind: dot
cost_volume: dot
resolution: [480, 640]
num_depth_planes: 64
matching_scale: 0.25
matching_feature_dims: 16
mlp_channels: []
vit:
  embed_dim: 768
  depth: 12
  num_heads: 12
  mlp_ratio: 4.0
  patch_size: 14
  pos_grid: 37
  interpolate_offset: 0.1
mono_layers: [0, 2, 4, 5, 8, 11]
fused_blocks: [2, 5, 8, 11]
cv_output_blocks: [2, 5, 8, 11]
patch_embed_channels: [128, 256]
patch_embed_projections: [96, 192]
dpt_features: 128
dpt_out_channels: [96, 192, 384, 768]
dpt_head_features: 32
prediction_scale: 1.0
