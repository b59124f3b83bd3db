"""The YAML files read by the code, installed as the package ``mvsa_configs`` (pyproject.toml).

Looked up by ``mvsa.config.read_config_file``: ``mvsa_hero.yaml`` / ``mvsa_dot.yaml`` (the MVSA
architectures, keys documented in ``mvsa.config.MVSAConfig``) and ``splat_losses.yaml`` (the
defaults of mvsa-splatfacto's regulariser terms, keys documented in ``mvsa_splat.splat.losses``).
"""
