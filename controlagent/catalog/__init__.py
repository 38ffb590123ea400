"""The model catalog and settings: the registry of models and adapters, file checks, the config file, input limits."""
