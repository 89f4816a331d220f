"""Model-predictive ensemble control of the nanowires (paper Section III-C, Eq. 10).

Every step the controller solves, from the observed poses,

    min   sum_{j=1..N} (q + q_N [j = N]) sum_i w_i^2 |p_i(j) - p_i,target|^2
        + r sum_{j=0..N-1} |u(j)|^2  +  w_alignment sum_{j,i} a_i(j)^2
        + w_detour sum_{j,i} (|p_i(j+1) - p_i(j)| - (d_i(j) - d_i(j+1)))^2
    s.t.  pose(j+1) = F(pose(j), u(j))                (the nominal model, multiple shooting)
          |u_k(j)| <= u_bound
          [alignment = "hard" only: the field at every wire along its heading]
          [near pairs: their distance along the line between them kept]

and applies u(0). Distances in um and voltages in V, so q is per um^2 and r per V^2; d_i(j) is
wire i's distance to its target, so the last term weighs each step's detour. The package
by idea: ``settings`` (the [controller] keys, checked), ``problem`` (the NLP, built in named
stages, solved in a killable child), ``rti`` (the same prediction by a few real-time iterations a
step, ``scheme = "rti"``), ``separation`` (keeping wires apart), ``controller`` (the step). Each setting, and the tuning behind it: docs/controllers.md.
"""

from controller_service.mpc.controller import MPCController
from controller_service.mpc.problem import MPCProblem, compile_problems
from controller_service.mpc.rti import RTIProblem
from controller_service.mpc.separation import pair_gaps, pair_slots, separation_parameters, separations
from controller_service.mpc.settings import MPCSettings

__all__ = [
    "MPCController", "MPCProblem", "MPCSettings", "RTIProblem", "compile_problems", "pair_gaps", "pair_slots",
    "separation_parameters", "separations",
]  # fmt: skip
