"""Tasks compose field + sampler + renderer and define loss and metrics; one config tree each.

`ngpkit.tasks.registry` names the methods (`get_method`); `ngpkit.tasks.protocol` is what the
training loop and the layers above see of a task.
"""

from ngpkit.tasks.registry import METHOD_NAMES, Method, build_config, get_method

__all__ = ["METHOD_NAMES", "Method", "build_config", "get_method"]
