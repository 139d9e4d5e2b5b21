"""The full ring truss, batched over many rings (docs/model.md section 2).

N sections close a ring: section k spans verticals k and k+1 (mod N). The synchronizing joints
keep the polygon equiangular, so section k always points along e_k = (cos 2 pi k/N, sin 2 pi k/N)
(z is the ring axis; the ring does not turn about it). Vertex k sits at
p_k = p_0 + sum_{j<k} w_j e_j with w_j = 2a sin(phi_j/2), and every rod endpoint is an explicit
function of q = (p_0, phi_0 .. phi_{N-1}); the V hinges fold outward, away from the axis.

Dynamics, per ring, in O(N): the ring is cut at vertical 0 into a serial chain of N bodies
(body k = vertical k and the six half rods of section k; every rod only translates, so each
body's kinetic energy is 1/2 [v_k; phidot_k]^T [[A I, b_k], [b_k^T, mu_k]] [v_k; phidot_k] in its
base velocity v_k and its fold rate). An articulated-body recursion (backward: 2 x 2
articulated inertias; forward: accelerations) solves the chain with the loop-closure force
Lambda at the cut as an unknown; the closure rows sum_k (w'_k phiddot_k + w''_k phidot_k^2) e_k = 0
then give Lambda from a 2 x 2 Schur complement. Near full deployment that 2 x 2 vanishes like
w'^2 (w' = a cos(phi/2)): it is solved by a pseudo-inverse that drops an eigenvalue below a
cut-off relative to the largest one and to the matrix's size far from straight, so a closure
row carried only by nearly straight sections is dropped instead of inverted (their widths hardly
move: the closure error is ~ a (pi - phi)^2 / 4 there). After every RK4 piece the closure is
restored by a Gauss-Newton projection of the free phi_k and its velocity rows by a least-norm
correction of phidot. A substep is cut into shorter pieces while a hinge turns fast (see
PIECE_TURN_RAD).

Events, found at the end of a piece and then placed: the piece is redone up to the first
crossing (quintic Hermite through both ends' phi, phidot, phiddot, then one Newton step from the
redone state), the event applied, and the piece finished from there.
- latch: a hinge reaching phi_d (within LATCH_ZONE_RAD) locks there for good; its latch time and
  rate are recorded. If the sections still free then lie in a closed half-plane of directions,
  the closure holds them straight: they latch with it as one group (same time, same rate, same
  `latch_group`), except an antipodal pair on the half-plane's edge, which keeps one degree of
  freedom.
- fold stop: a hinge reaching phi_min stops there (hard, plastic contact); it is released at the
  start of a piece when, freed, it would accelerate open.
Every lock is a perfectly plastic impact, where the hinges are: the velocities jump to the
momentum-consistent ones (the generalized momenta of the free coordinates are kept, the closure
holds; a floating ring keeps its linear momentum), then the locked hinge, at rest, is set onto
straight or the stop; the kinetic energy the event takes is accumulated in `impact_loss_j`.

The cables: M motors (M divides N), motor m at vertical m N/M reeling its own cable over sections
m N/M .. (m + 1) N/M - 1 (M = N: a drive per section); three pulleys per section (top, diagonal,
bottom), the tension falling by exp(-mu_p beta) at each. The hinge torque at the cable's i-th
pulley (counted from its motor) is r_i times the tension arriving there, r_i exp(-mu_p beta i) T,
so sum_k Q_k = T (a_top + a_bot + a_diag psi'(phi_k)) with those arms a at section k. The radii
are uniform (r_p), graded (r_p exp(mu_design beta i): every hinge gets r_p T when the real
cable's mu_p, which may differ per ring, is the design's) or given per pulley. The motor's work
is T times the cable it reels in, sum over its pulleys of r_i dtheta_i; with mu_p > 0 it exceeds
the hinges' work by the capstan loss.

A latch's record is bounded by the ring's state: its time lies in the control step that latched
it, and its rate is at most what the ring's energy allows (its kinetic energy at the step's
start plus the cable's work on the hinges since, less friction and impacts; see latch_record
and energy_scale). In float32 a hinge creeping into the latch zone, or whipped near straight
where the closure is ill-conditioned, would otherwise get a record after the episode or
thousands of rad/s.

In Newton's manner the data are plain: a `RingModel`, a `RingState`, a `RingControl` (the motor
tensions [N]), and `ring_step()` advancing every ring by one control period (capturable in a CUDA
graph). Kernels are built per (scalar type, N); the step has two: one thread per ring (the
default), and a block of threads per ring with a lane per section (docs/model.md section 2.21).

The modules, each one job:
- `params`: RingParams, load_ring, the hinge modes and the kernels' tolerances;
- `layout`: host geometry and cable (numpy): directions, vertices, rods, pulleys, cable terms;
- `funcs`: the dynamics as Warp functions (loads, section terms, chain solve, momenta,
  projection, RK4 pieces), `make_funcs(dtype, n)`;
- `events`: latches and fold stops as Warp functions (crossings, placing, records, groups,
  impacts, release), `make_event_funcs(dtype, n)`;
- `kernels`: the step, reset and diagnostics kernels, `make_kernels(dtype, n)` -> RingKernels;
- `model`: RingModel, RingState, RingControl and their launches;
- `rollout`: one ring open loop under a motor-tension schedule.
"""

import warp as wp  # noqa: F401  (ring.wp: callers name the scalar types through it)

from kernels import quiet_warp
from kernels.ring.events import RingEventFuncs, make_event_funcs
from kernels.ring.funcs import RingFuncs, make_funcs
from kernels.ring.kernels import DIAGNOSTIC_NAMES, RingKernels, make_kernels
from kernels.ring.layout import (
    RING_ROD_NAMES,
    cable_arms_m,
    cable_layout,
    cable_terms,
    cable_terms_of,
    capstan_mu_array,
    friction_scatter_nms,
    motor_groups,
    pulley_index,
    pulley_radii,
    regular_base_m,
    ring_rod_endpoints,
    ring_rod_masses,
    ring_vertices,
    section_directions,
    section_factors,
)
from kernels.ring.model import (
    ROD_MASS_KINDS,
    RingControl,
    RingModel,
    RingState,
    check_braking,
    check_design,
    check_phi0,
    friction_array,
    make_ring_control,
    make_ring_model,
    make_ring_state,
    ring_diagnostics,
    ring_reset,
    ring_step,
    rod_mass_table,
    tension_from_command,
)
from kernels.ring.params import (
    CLOSURE_CUT,
    CUDA_BLOCK_DIM,
    ENERGY_TOL,
    EVENT_WINDOW,
    GRADINGS,
    KERNEL_OPTIONS,
    LATCH_ZONE_RAD,
    MAX_PIECES,
    MODE_FREE,
    MODE_LATCHED,
    MODE_STOPPED,
    MOTOR_LAYOUTS,
    PIECE_TURN_RAD,
    PROJECTION_PASSES_EVENT,
    PROJECTION_PASSES_SMOOTH,
    REFINE_STEP_RAD,
    REFINE_ZONE_RAD,
    RING_FILE,
    RING_SCHEMA,
    SUPPORTS,
    RingParams,
    load_ring,
    motors_of_layout,
)
from kernels.ring.rollout import ring_rollout, tension_per_step

quiet_warp()

__all__ = [
    "CLOSURE_CUT",
    "CUDA_BLOCK_DIM",
    "DIAGNOSTIC_NAMES",
    "ENERGY_TOL",
    "EVENT_WINDOW",
    "GRADINGS",
    "KERNEL_OPTIONS",
    "LATCH_ZONE_RAD",
    "MAX_PIECES",
    "MODE_FREE",
    "MODE_LATCHED",
    "MODE_STOPPED",
    "MOTOR_LAYOUTS",
    "PIECE_TURN_RAD",
    "PROJECTION_PASSES_EVENT",
    "PROJECTION_PASSES_SMOOTH",
    "REFINE_STEP_RAD",
    "REFINE_ZONE_RAD",
    "RING_FILE",
    "RING_ROD_NAMES",
    "RING_SCHEMA",
    "SUPPORTS",
    "RingControl",
    "RingEventFuncs",
    "RingFuncs",
    "RingKernels",
    "RingModel",
    "RingParams",
    "RingState",
    "cable_arms_m",
    "cable_layout",
    "cable_terms",
    "cable_terms_of",
    "capstan_mu_array",
    "check_braking",
    "check_design",
    "check_phi0",
    "friction_array",
    "friction_scatter_nms",
    "load_ring",
    "make_event_funcs",
    "make_funcs",
    "make_kernels",
    "make_ring_control",
    "make_ring_model",
    "rod_mass_table",
    "ROD_MASS_KINDS",
    "make_ring_state",
    "motor_groups",
    "motors_of_layout",
    "pulley_index",
    "pulley_radii",
    "regular_base_m",
    "ring_diagnostics",
    "ring_reset",
    "ring_rod_endpoints",
    "ring_rod_masses",
    "ring_rollout",
    "ring_step",
    "ring_vertices",
    "section_directions",
    "section_factors",
    "tension_from_command",
    "tension_per_step",
]
