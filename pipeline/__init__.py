"""softrom.pipeline — config, stage graph, artifact store, parallel backends and the CLI."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("softrom")
except PackageNotFoundError:  # running from a checkout without installation
    __version__ = "0.0.0+unknown"
