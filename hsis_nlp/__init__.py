"""hsis_nlp: example-based inverse linear blend skinning as CasADi NLPs.

Given a rest mesh and deformed poses with the same vertices, recover handle
transformations and per-vertex weights (Hyperspectral Inverse Skinning, Liu,
Tan, Deng and Gingold, CGF 2020), with the closest flat and the
minimum-volume enclosing simplex written once as CasADi NLPs and solved by
IPOPT (nlopt as a cross-check).
"""

__version__ = "0.1.0"

from .errors import HsisError, MeshError, RigError, ProblemError, SolverError  # noqa: F401,E402
from .mesh import load_animation, load_mesh, one_ring  # noqa: F401,E402
from .rig import Rig, lbs, load_rig, save_rig, read_skin_text, write_skin_text  # noqa: F401,E402
from .metrics import evaluate, e_rms  # noqa: F401,E402
from .pipeline import skin  # noqa: F401,E402
from . import pictures  # noqa: F401,E402
from .backends import solve  # noqa: F401,E402
from .problem_file import load_problem, save_problem  # noqa: F401,E402
