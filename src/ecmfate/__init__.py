"""ecmfate: 2D individual-based model of adipose tissue repair.

Re-implementation of Peurichard et al., "Extra-cellular matrix rigidity may dictate the
fate of injury outcome", J. Theor. Biol. 469 (2019) 127-136.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("ecmfate")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.1.0"

#: Bumped by hand whenever a change alters simulation results; the workflow passes it to
#: the simulation rules as a ``params:`` value so that such a change reruns them. What each
#: version changed, why, and which results it moved: docs/changelog.md.
MODEL_VERSION = "11"

from .params import ParameterError, Params  # noqa: E402
from .state import Tissue  # noqa: E402

__all__ = ["Params", "ParameterError", "Tissue", "__version__", "MODEL_VERSION"]
