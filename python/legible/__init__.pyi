from ._errors import (
    LegibleError as LegibleError,
    LegibleFileNotFoundError as LegibleFileNotFoundError,
    LegibleOSError as LegibleOSError,
    LegibleTypeError as LegibleTypeError,
    LegibleValueError as LegibleValueError,
)
from ._legible import (
    ActResult as ActResult,
    Agent as Agent,
    Episode as Episode,
    Model as Model,
    PolicySet as PolicySet,
    __version__ as __version__,
    get_threads as get_threads,
    set_threads as set_threads,
)

__all__ = [
    "ActResult",
    "Agent",
    "Episode",
    "LegibleError",
    "LegibleFileNotFoundError",
    "LegibleOSError",
    "LegibleTypeError",
    "LegibleValueError",
    "Model",
    "PolicySet",
    "__version__",
    "get_threads",
    "set_threads",
]
