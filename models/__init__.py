"""Model registry data (registry.toml) and small shipped model files."""
