"""Derivatives of what a granular physicist measures, by three paths.

* :mod:`~jaxgran.gradients.directions`: tangents in contact-parameter space
  (``system_tangent``) and the check that a model can be differentiated along them;
* :mod:`~jaxgran.gradients.forward`: ``jax.jvp`` / ``jax.jacfwd`` through relaxations,
  quasi-static steps, legs and whole cycles (a recorded path replayed as one pure
  function); the FIRE iterations and the tangential history are differentiated.
* :mod:`~jaxgran.gradients.quasistatic`: forward sensitivities of a path's relaxed states
  by one linear solve per step (the incremental quasi-static tangent: sticking contacts
  elastic, sliding ones at their Coulomb limit), instead of differentiating FIRE.
* :mod:`~jaxgran.gradients.implicit`: reverse mode at a relaxed state, by implicit
  differentiation of the force balance (``custom_vjp``, matrix-free GMRES adjoint).
* :mod:`~jaxgran.gradients.dynamics`: reverse mode through a fixed number of Verlet
  steps (``lax.scan`` with nested checkpointing, memory ~ sqrt(steps)).

Where the maps are not smooth (contacts made or broken, slips starting) the derivative is
one-sided; :func:`~jaxgran.gradients.forward.path_events` counts those events. See
``docs/gradients.md``.
"""

from jaxgran.gradients.directions import (PARAMETERS, check_direction, system_tangent,
                                          with_params)
from jaxgran.gradients.forward import (
    Path,
    ReplayOutput,
    cycle_observables,
    loop_sensitivities,
    member_output,
    padded_displacements,
    path_events,
    replay,
    run_replay,
)
from jaxgran.gradients.held import Edges
from jaxgran.gradients.implicit import (
    Adjoint,
    edge_contacts,
    equilibrium,
    newton_polish,
    solve_adjoint,
)
from jaxgran.gradients.quasistatic import (
    StepAnchors,
    Tangent,
    TangentOutput,
    anchored_path,
    quasi_static_tangent,
)
from jaxgran.gradients.tangent_run import loop_tangents, record_anchors

__all__ = ["PARAMETERS", "Adjoint", "Edges", "Path", "ReplayOutput", "StepAnchors", "Tangent",
           "TangentOutput", "anchored_path", "cycle_observables", "edge_contacts", "loop_sensitivities",
           "loop_tangents", "member_output", "padded_displacements", "equilibrium",
           "newton_polish", "path_events", "quasi_static_tangent", "record_anchors", "replay",
           "run_replay", "solve_adjoint", "system_tangent", "with_params", "check_direction"]
