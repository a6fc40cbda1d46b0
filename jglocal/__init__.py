"""jglocal: the glocal (hierarchical LQR) controller of a mecanum vehicle with wheel slip, in JAX.

Pipeline (one module per stage):
``params -> friction -> wheel (eq. 4) -> linearize (jacfwd, D2) -> riccati (CARE, implicit
gradient) -> hlqr (eqs. 12-19) -> rollout (lax.scan) -> metrics / surrogates -> regulation``
(the Sec. V experiment),
and at the vehicle level ``vehicle (nonlinear plant) -> trajectory -> upper (tracking,
allocation) -> lower (the hierarchical LQR on the plant) -> closed_loop (simulation)``.

Importing jglocal does not change JAX's global configuration: call
``jglocal.runtime.configure()`` in your entry point (script, notebook, test session) to turn on
float64 for design and gradients (D13).
"""

from jglocal import (
    closed_loop,
    friction,
    hlqr,
    linearize,
    lower,
    metrics,
    params,
    regulation,
    riccati,
    rollout,
    trajectory,
    upper,
    vehicle,
    wheel,
)
from jglocal.friction import Burckhardt, surface
from jglocal.hlqr import HlqrDesign, design
from jglocal.params import (
    OperatingPoint,
    Plant,
    Robot,
    Tire,
    Vehicle,
    Weights,
    complete_graph,
    default_plant,
    design_plant,
    information_structure,
    paper_weights,
    ring_graph,
    symmetric_plant,
    vehicle_weights,
)
from jglocal.riccati import CareError, CareSolution, CareStatus, solve_care

__version__ = "0.1.0"

__all__ = [
    "friction",
    "params",
    "wheel",
    "linearize",
    "riccati",
    "hlqr",
    "rollout",
    "metrics",
    "regulation",
    "vehicle",
    "trajectory",
    "upper",
    "lower",
    "closed_loop",
    "Burckhardt",
    "surface",
    "Vehicle",
    "Tire",
    "OperatingPoint",
    "Plant",
    "Robot",
    "Weights",
    "default_plant",
    "design_plant",
    "symmetric_plant",
    "paper_weights",
    "vehicle_weights",
    "information_structure",
    "complete_graph",
    "ring_graph",
    "solve_care",
    "CareSolution",
    "CareStatus",
    "CareError",
    "design",
    "HlqrDesign",
]
