"""The shipped configuration, missions and vehicles: package data of ``companion.defaults``
(read through importlib.resources, see companion.config.CONFIG_DIR)."""
