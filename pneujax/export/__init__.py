"""Export a controller as a self-contained C99 module (``pneujax export``).

* :func:`export_controller` — the module's text (:class:`ExportedModule`) from the controller's
  own ``init``/``step`` jaxpr (:mod:`pneujax.export._module`);
* :class:`UnsupportedPrimitive` — the ``ValueError`` raised for a primitive the generator
  (:mod:`pneujax.export._lower`) does not know.
"""

from __future__ import annotations

from ._lower import UnsupportedPrimitive
from ._module import DTYPES, ExportedModule, c_identifier, export_controller

__all__ = ["DTYPES", "ExportedModule", "UnsupportedPrimitive", "c_identifier", "export_controller"]
