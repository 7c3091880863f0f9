"""cvfit: estimate left-ventricle elastances from non-invasive measurements of one heartbeat."""

from ._jaxconfig import configure as _configure

_configure()

__version__ = "0.1.0"
