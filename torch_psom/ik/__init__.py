"""Inverse kinematics learned from measured movements: Algorithms 1 and 2 of the paper.

:class:`ClassicIK` (Algorithm 1) is one PSOM over all ``n`` joints that maps them to the end pose
``F``. :class:`CompositeIK` (Algorithm 2) cuts the arm at points ``I_1 ... I_c`` of links
``k_1 < ... < k_c`` into ``c + 1`` virtual robots: the first maps joints ``1..k_1`` to ``F_I1``,
each middle one joints ``k_j+1..k_(j+1)`` to ``F_Ij^-1 F_I(j+1)``, the last joints ``k_c+1..n`` to
``F^-1 F_Ic``. A target ``T`` is reached where ``N_1 ... N_c = T N_(c+1)`` (Eq. 4; ``c = 1`` is the
paper's ``NA = T NB``): the solve moves the last PSOM's poses by ``T``, starts at the closest pair
of stored poses and minimises the residual over all joints at once. The classic solve is the
same with nothing on the right: ``N_1 = T``.

Both fit from raw measurements by least squares (:mod:`torch_psom.fit`), choosing their basis
from the data unless told; solve batches of targets of any leading shape on any device in
bounded memory; restart the targets a first start leaves in a false minimum; flag the targets
they cannot reach; measure themselves on held-out movements; fold new movements in; and log to
TensorBoard.

What ``converged`` means: the model reaches the target, as far as its own rigidity allows. How
far the model is from the real arm is what ``validate`` measures.

The package, one concern per module:

============  ===================================================================================
module        holds
============  ===================================================================================
models        ``ClassicIK``, ``CompositeIK`` and their ``fit``
learned       ``LearnedIK``, their shared base: settings, caches, the public methods
requests      a solve's arguments checked and put in the model's terms
relation      the relation ``N_1 ... N_c = T N_(c+1)``: poses, residual, end frame
criteria      when a target is reached or out of reach; the verdict on a solve
starts        the start search over the stored poses
driver        chunks, first and further starts, posture phases, targets out of reach
compiled      the compiled small-batch solve
context       context inputs and the setups at fixed values
path          a path of targets solved in order, long steps followed, jumps flagged
arguments     a fit's options split and checked once, the log's checks, the learned ranges
fitting       the fit of each PSOM, the movements' checks, validation, the fold of an update
updates       the whole new state of a model after an update, computed before it is taken
end_frames    a model learned from the end frame alone: its chain, then its virtual robots
chain_fit     the chain's fit to end frames, and its refit by an update (tensors in, chain out)
chain_starts  where that fit starts: factor PSOMs, rigid starts, alternating least squares
judgement     what a log of end frames determines of a chain
chain         the chain such a model learns (``LatentChain``; ``FactorChain``: factor PSOMs)
rigid         ``RigidChain``: a fixed frame before every joint and after the last, unit axes
sessions      a log in sessions: each session's base and tool, reported; rows that are one
residual      past the rigid chain: the virtual robots refitted to the log, kept if better
urdf          the rigid chain written as a URDF (plain XML), refused where there is none
nominal       a nominal model registered on a log (base, tool, reading); a fit's start from it
changes       the chain against a nominal model: what changed, joint by joint
saved         the saved form of a model, older versions migrated
settings      the solve settings and their defaults
results       ``IKStatus``, ``IKResult``, ``Validation``
stats         error statistics
============  ===================================================================================
"""

from torch_psom.ik.changes import Changes, place, what_changed
from torch_psom.ik.learned import LearnedIK
from torch_psom.ik.models import ClassicIK, CompositeIK
from torch_psom.ik.nominal import Placement, Reading, register
from torch_psom.ik.results import IKResult, IKStatus, Validation
from torch_psom.ik.settings import Settings
from torch_psom.ik.stats import Errors, Stats

__all__ = [
    "Changes",
    "ClassicIK",
    "CompositeIK",
    "Errors",
    "IKResult",
    "IKStatus",
    "LearnedIK",
    "Placement",
    "Reading",
    "Settings",
    "Stats",
    "Validation",
    "place",
    "register",
    "what_changed",
]
