"""jaxvesicle: fluid vesicles wrapping spherical nanoparticles, in JAX.

Importing the package turns on ``jax_enable_x64``: float64 is the default
precision of every computation; float32 is a measured option (pass float32
arrays, or ``--dtype float32`` on the command line).

Modules: `mesh` (meshes, validation, I/O), `host_geometry` (numpy areas,
volumes, ray casts and particle sites, host side), `shapes` (spheroids,
stomatocytes, wrapped starts), `geometry` (discrete differential geometry),
`energies`, `forces`; the public names below are re-exported.
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from . import energies as energies  # noqa: E402
from . import forces as forces  # noqa: E402
from . import geometry as geometry  # noqa: E402
from . import host_geometry as host_geometry  # noqa: E402
from . import mesh as mesh  # noqa: E402
from . import shapes as shapes  # noqa: E402
from .geometry import Geometry as Geometry  # noqa: E402
from .geometry import compute_geometry as compute_geometry  # noqa: E402
from .mesh import Mesh as Mesh  # noqa: E402
from .mesh import icosphere as icosphere  # noqa: E402
from .mesh import load as load  # noqa: E402
from .mesh import save as save  # noqa: E402
from .mesh import validate_mesh as validate_mesh  # noqa: E402
from .shapes import spheroid as spheroid  # noqa: E402
from .shapes import spheroid_with_reduced_volume as spheroid_with_reduced_volume  # noqa: E402

__version__ = "0.1.0"
