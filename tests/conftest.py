"""Shared pytest configuration."""

from hypothesis import HealthCheck, settings

settings.register_profile("default", deadline=None, max_examples=150,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("default")


def pytest_sessionfinish(session, exitstatus):  # noqa: ARG001 - pytest's hook signature
    """Close every llama.cpp model before the interpreter shuts down (no ``Llama.__del__`` noise)."""
    import gc
    import sys

    if "controlagent.llm.llamacpp" in sys.modules:
        sys.modules["controlagent.llm.llamacpp"].release_models()
    gc.collect()
