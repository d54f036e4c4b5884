r"""Discounted LQR: the exact stability threshold gamma*, Theorem 3.2, Theorem 4.4 as
printed, and sound multi-step certificates (paper §3-4, Appendix C).

Notation: ``x_{k+1} = A x_k + B u_k``, ``l(x, u) = x'Qx + u'Ru``, ``Q >= 0``, ``R > 0``,
``(A, B)`` stabilizable, ``(A, Q)`` detectable (assump:linear_system). ``P`` is the
undiscounted ARE solution (gamma = 1); ``P_gamma``, ``K_gamma``, ``F_gamma`` the discounted
ones. Every certificate is ``V_gamma(x) = x'(P_gamma + S_0/varpi)x``
(eq:generalized_augmented_function), and "gamma > b" means: certified for every
``gamma in (b, 1]``.

The derivations are numbered sections, each in the docstring of the module that implements it:

1. The discounted ARE, with gamma where it belongs: :mod:`lyapverify.lqr.riccati`
   (``dare``, ``dlqr``, ``closed_loop``).
2. gamma* (the exact threshold), scan + bisection: :mod:`lyapverify.lqr.thresholds`
   (``scan_threshold``, ``ClosedLoopGrid``, ``gamma_star``).
3. Theorem 3.2 (one step) and why ``varpi = 1``; 4. Theorem 4.4 as printed is not sound;
   5. the minimal correction gains nothing; 6. the sound multi-step theorem (telescoped
   LMIs); 8(a). the LMI re-derived without the solver: :mod:`lyapverify.lqr.lmis`
   (``LMIBank``, ``pick_solver``, ``sdp_solvers``).
7. The value function alone: :mod:`lyapverify.lqr.value_function` (``ValueFunctionMethod``).
8(b). The exact closed-loop check of every reported bound: :mod:`lyapverify.lqr.checks`
   (``decrease_margin``, ``check_certificate``).

The sigma search of Remark 4.5 is :mod:`lyapverify.lqr.sigma_search`; the task's runner
(``run``, named by the task registry) :mod:`lyapverify.lqr.task`, its terminal table
:mod:`lyapverify.lqr.table`; the failures (``LQRSolverError``, ``LQRTimeout``)
:mod:`lyapverify.lqr.errors`.
"""

from lyapverify.lqr.checks import CertificateCheck, check_certificate, decrease_margin
from lyapverify.lqr.errors import LQRSolverError, LQRTimeout
from lyapverify.lqr.lmis import (
    PUBLISHED_FIG2_SIGMAS,
    PUBLISHED_FIG2_VALUES,
    SDP_SOLVER_ORDER,
    LMIBank,
    LMIResult,
    SolveInfo,
    pick_solver,
    published_fig2_sigmas,
    sdp_solvers,
)
from lyapverify.lqr.riccati import (
    ClosedLoop,
    LQRSystemData,
    closed_loop,
    dare,
    dlqr,
    spectral_radius,
)
from lyapverify.lqr.sigma_search import search_sigma, simplex_grid
from lyapverify.lqr.table import format_report_table
from lyapverify.lqr.task import METHODS, run
from lyapverify.lqr.thresholds import (
    ClosedLoopGrid,
    Threshold,
    gamma_grid,
    gamma_star,
    scan_threshold,
)
from lyapverify.lqr.value_function import ValueFunctionMethod

__all__ = [
    "METHODS",
    "PUBLISHED_FIG2_SIGMAS",
    "PUBLISHED_FIG2_VALUES",
    "SDP_SOLVER_ORDER",
    "CertificateCheck",
    "ClosedLoop",
    "ClosedLoopGrid",
    "LMIBank",
    "LMIResult",
    "LQRSolverError",
    "LQRSystemData",
    "LQRTimeout",
    "SolveInfo",
    "Threshold",
    "ValueFunctionMethod",
    "check_certificate",
    "closed_loop",
    "dare",
    "decrease_margin",
    "dlqr",
    "format_report_table",
    "gamma_grid",
    "gamma_star",
    "pick_solver",
    "published_fig2_sigmas",
    "run",
    "scan_threshold",
    "sdp_solvers",
    "search_sigma",
    "simplex_grid",
    "spectral_radius",
]
