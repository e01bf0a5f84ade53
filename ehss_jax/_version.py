"""The installed package version (a module of its own, so that every layer can read it
without importing the package's public surface)."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("ehss-jax")
except PackageNotFoundError:  # running from a source tree without installing
    __version__ = "0.0.0+local"
