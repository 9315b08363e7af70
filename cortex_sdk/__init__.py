"""Cortex SDK: plan-and-act robot control with a flow-matching world model.

The stable core: the plugin contract (:mod:`cortex_sdk.contract`), plugin
discovery (:mod:`cortex_sdk.registry`), typed configuration
(:mod:`cortex_sdk.config`) and the error tree (:mod:`cortex_sdk.errors`).
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("cortex-sdk")
except PackageNotFoundError:  # running from a source tree without installing
    __version__ = "0.0.0+local"

__all__ = ["__version__"]
