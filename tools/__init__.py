"""The user-facing tools, installed as ``companion.tools`` (entry points in pyproject.toml)."""
