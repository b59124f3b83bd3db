"""`ns-train mvsa-splatfacto`: the nerfstudio method (configs, datamanager, model, losses)."""
