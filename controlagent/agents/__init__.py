"""The central router, the single design loop driven by six agent specs, the expert engineer."""
