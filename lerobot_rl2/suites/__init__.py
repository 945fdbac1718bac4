"""Suite tables shipped as package data (read with :mod:`importlib.resources`): ``<suite>.yaml``."""
