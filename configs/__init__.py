"""Packaged YAML configs: robot files, dataset recipes, training and retraining configs.

Installed as `cablesquad.configs` (see pyproject.toml); read through `cablesquad.paths`.
"""
