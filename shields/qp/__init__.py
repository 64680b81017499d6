"""The CBF-QP layer both shield stages use (``CBFQP``), with its backends, memory and rungs.

``layer``: the object and its ladder (shortcut -> certificate -> exact solve -> relaxed -> failed);
``dense``: the dense daqp rung with its compiled problem builder and certificate; ``generation``: constraint
generation over clusters for large QPs; ``relaxed``: the slack-penalised rung by finite Newton steps;
``memory``: the active set a layer keeps between calls; ``backends``: the solver calls and the one
acceptance test.
"""

from .backends import FEASIBILITY_TOL, LARGE_SOLVER, backend_solve, choose_solver
from .layer import CBFQP, DENSE_ROWS_BELOW, REMEMBER_FROM_ROWS, QPResult, redundant, solve_cbf_qp
from .memory import ActiveSetMemory, row_keys
from .relaxed import relaxed_newton

__all__ = [
    "CBFQP",
    "DENSE_ROWS_BELOW",
    "FEASIBILITY_TOL",
    "LARGE_SOLVER",
    "REMEMBER_FROM_ROWS",
    "ActiveSetMemory",
    "QPResult",
    "backend_solve",
    "choose_solver",
    "redundant",
    "relaxed_newton",
    "row_keys",
    "solve_cbf_qp",
]
