# MVSAnywhere "tiny": the hero code paths (view_agnostic_mlp cost volume, resnet matching encoder,
# DINOv2-style mono ViT, cost-volume ViT, DPT) with 4-block, 96-wide ViTs and narrow DPT/patchifier
# widths (~1.5 M parameters instead of 202 M), so that a CPU can train it in minutes: tests and the
# README example of `mvsa_splat train-mvsa --kind tiny`. No released weights; train it yourself.
# Read by mvsa.build_model("tiny") (mvsa.config.load_config). Every key is a field of
# mvsa.config.MVSAConfig (vit: VitConfig); what it means is that field's docstring.
kind: tiny
cost_volume: view_agnostic_mlp
resolution: [96, 128]
num_depth_planes: 32
matching_scale: 0.25
matching_feature_dims: 16
mlp_channels: [46, 32, 32, 2]
vit:
  embed_dim: 96
  depth: 4
  num_heads: 3
  mlp_ratio: 4.0
  patch_size: 14
  pos_grid: 37
  interpolate_offset: 0.1
mono_layers: [0, 1, 2, 3]
fused_blocks: [2, 3]
cv_output_blocks: [0, 1, 2, 3]
patch_embed_channels: [32, 64]
patch_embed_projections: [24, 48]
dpt_features: 32
dpt_out_channels: [24, 48, 96, 192]
dpt_head_features: 16
prediction_scale: 1.0
