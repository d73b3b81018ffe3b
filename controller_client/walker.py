"""The walking client loop: robot state -> ALIP state -> MPFC -> swing and OSC -> torques.

One :class:`Walker` object holds the controller's explicit state (stance
side, phase, timers in control ticks, the latest MPFC plan, the swing
trajectory, the foothold set in use). :meth:`Walker.tick` is called once per
control tick (1 kHz) with the latest :class:`~controller_client.robot.RobotSample`
and returns joint torques; time is the sample's, counted by the caller in
physics steps. :func:`run_walk` drives a :class:`SimulatedRobot` with it.

Gait (Acosta & Posa 2023): single stance of ``t_ss_s``, then double stance
of ``t_ds_s``. The stance switches when the swing foot touches down (a toe or
heel contact after ``touchdown_min_fraction`` of the swing), with a time
fallback ``touchdown_late_s`` after the planned end of swing. The MPFC runs
every ``control_rate_hz / mpfc_rate_hz`` ticks during single stance; the
swing spline is re-planned from its fixed start through the raised waypoint
to the latest footstep; the CoM height follows the least-inclined plane
through the stance foot and that footstep.

Footholds come from a :class:`FootholdSource`: :class:`TerrainFootholds`
(in-process ground truth, for tests), or :class:`ServiceFootholds` (the
mapping service over ``foothold_api``). The stale-footholds policy
(:func:`foothold_policy`): a set older than ``stale_after_s`` (200 ms) is
kept up to ``stale_limit_s`` (1 s); older than that the MPFC plans on the
plane under the stance foot and the commanded speed ramps to zero.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from controller_client.alip import SagittalResidual
from controller_client.mpfc import MPFC, MPFCParams, MPFCSolution
from controller_client.osc import BipedOsc, OscConfig, OscReference, yaw_rotation
from controller_client.robot import RobotSample, SimulatedRobot
from controller_client.swing import SwingConfig, SwingTrajectory
from foothold_api.config import check_choice, check_nonnegative, check_positive, check_range
from foothold_api.errors import ConfigError
from foothold_api.messages import ConvexFoothold, FootholdSet, Header, RobotState

__all__ = [
    "WalkerConfig",
    "Walker",
    "FootholdSource",
    "TerrainFootholds",
    "ServiceFootholds",
    "foothold_policy",
    "flat_foothold_under",
    "Touchdown",
    "WalkLog",
    "run_walk",
    "least_inclined_plane",
    "make_walker",
    "walker_mpfc_params",
    "inset_foothold",
    "entry_edge",
    "inset_foothold_by_edge",
    "edge_margins",
    "clip_to_disc",
    "reach_limited_com_height",
]

logger = logging.getLogger(__name__)

SIDES = ("left", "right")


def _other(side: str) -> str:
    return "right" if side == "left" else "left"


@dataclass(frozen=True)
class WalkerConfig:
    """Client-loop settings.

    Parameters
    ----------
    control_rate_hz : float
        OSC rate (1 kHz, ANCHOR_FACTS); must equal the physics rate / an
        integer (checked by :func:`run_walk`).
    mpfc_rate_hz : float
        MPFC rate (issue: default 100 Hz); ``control_rate_hz`` must be an
        integer multiple.
    com_height_m : float
        H of the CoM reference plane and of the MPFC's ALIP. The authors'
        simulation uses 0.85 m for Cassie; this biped's hip-pitch-to-sole
        reach is 0.975 m with its hip pitch 0.88 m above the sole when the CoM
        is at 0.85 m, so across a 15 cm riser the trailing foot could not stay
        on the lower tread in double stance (it lifted off and the robot
        bounced, measured). 0.78 m leaves 7 cm more reach: measured on the
        15 cm x 0.5 m stairs at 0.5 m/s the ascent then completes (fell at
        6.7 s on the descent instead of 4.8 s on the first riser); flat ground
        at 0.75 m/s walks 4/4 seeds (mean 0.68 m/s), the curb 3/3
        (docs/walking.md, third round).
    stand_time_s : float
        Double stance before the first step.
    foothold_margin_m : float
        Footholds are shrunk by this much before the MPFC sees them: the
        blade's half length (0.09 m) plus 2 cm, so the whole foot lands on
        the face (paper, "Challenges": the margin for the blade foot).
    foothold_margin_wall_m : float or None
        Margin instead of ``foothold_margin_m`` for an edge with a higher
        face right outside it (a riser up: the back of a tread coming down a
        staircase, its front going up), where the swing foot passes over
        that face's nosing; None: the same margin everywhere.
    foothold_margin_down_m : float or None
        Margin for such an edge at the back of a face along the heading (the
        face the robot steps down onto: the heel passes the nosing above it);
        None: ``foothold_margin_wall_m`` (or ``foothold_margin_m``).
    alip_momentum : {"contact", "com", "hybrid"}
        The ALIP's ``L``: ``"contact"`` (default) is the whole-body angular
        momentum about the contact point (the paper's definition); ``"com"``
        leaves out the centroidal part, ``m (c - p) x v_c``, so that ``L`` and
        the CoM velocity obey the ALIP relation exactly; ``"hybrid"`` takes
        the lateral component from ``"com"`` and the sagittal from
        ``"contact"``. Measured here (3 seeds each): ``"contact"`` walked 10 s
        at 0.5 m/s 3/3 but stepped in place 0/3 (the lateral momentum at
        touchdown fell 15-20 % short of the MPFC's prediction each step, the
        swing leg and pelvis carrying centroidal momentum); ``"com"`` stepped
        in place 3/3 and walked 0/3; ``"hybrid"`` 0/3 for both.
    mpfc_reset_hold : {"zoh", "foh"}
        Double-stance CoP profile the MPFC's reset map assumes (passed to
        ``MPFCParams.reset_hold`` by :func:`make_walker`). The paper uses the
        first-order hold; here the zero-order hold (the CoP at the new foot
        from the start of double stance) with a fast OSC load transfer
        (``ds_load_transfer_s``) matched what the robot does: measured on
        flat ground at 0.75 m/s, "foh" fell after 3-5 s on every seed, "zoh"
        walked 10 s on 5/5 seeds (docs/walking.md).
    mpfc_stance_width_m : float
        ``MPFCParams.stance_width_m`` set by :func:`make_walker` and
        ``cli_walk.simulate_walk``. The authors' simulation uses 0.30 m for
        Cassie; on this biped 0.30 m left a lateral oscillation with a
        two-stride period that grew over 20 s at 0.75 m/s (per-side spread of
        the touchdowns' y 0.14 m), 0.33 and 0.36 m walk 20 m with step
        lengths constant to 0.5 mm (docs/walking.md, fourth round).
    mpfc_max_step_length_m : float or None
        ``MPFCParams.max_step_length_m`` set by :func:`make_walker` and
        ``cli_walk.simulate_walk``: a bound on the sagittal length of every
        planned step (docs/walking.md, step-length limit). None: off.
    ds_load_transfer_s : float
        Time over which the OSC moves the vertical load onto the new stance
        foot at the start of double stance (the share grows linearly, then
        stays 1). Two thirds of ``T_ds``, measured: with the whole ``T_ds``
        the zero-order-hold MPFC overshot the command (0.595 m/s at 0.5,
        0.815 at 0.75); with a third of it the speed was right at 0.5 m/s
        (0.507) but every 0.75 m/s walk fell; with two thirds 0.536 and 0.792
        m/s, no falls.
    swing_pitch : {"plane", "foothold"}
        Swing-foot pitch target: ``"plane"`` ``-atan(k_x)`` of the CoM plane
        (the authors' rule), ``"foothold"`` the slope of the chosen
        foothold along the heading (default: flat on a stair tread, so the
        blade lands on its whole length instead of the heel first; measured
        on the 15 cm x 0.5 m stairs, the first step up then landed on the
        tread instead of 2 cm above it on its heel).
    swing_edge_waypoint : {"off", "down", "up_down"}
        Hand the swing planner the nosing the foot passes, so that the raised
        waypoint clears that edge (``SwingConfig.edge_clearance_m``) instead
        of following the authors' apex rule: on a step down where the swing
        path leaves the true foothold the swing foot stands on (``"down"``
        and ``"up_down"``), on a step up where it enters the chosen foothold's
        true polygon, before the margin (``"up_down"``). Default ``"down"``: with the crouch
        and the blend the heel otherwise landed on the curb's edge stepping
        down (0/3); ``"up_down"`` went further on the 0.5 m stairs (4.2-4.9 m
        against 3.0-3.5 m) and less far on the 1 m stairs (2.6-3.0 against
        3.7-4.8 m).
    max_step_m : float
        When > 0, every foothold handed to the MPFC is cut to the disc of
        this radius around the stance foot: a reach limit on the next step
        (``mpfc_max_step_length_m`` is the MPFC's own step-length row). It also bounds the later
        steps of the horizon around the same foot, so it makes the plan
        slow down; 0 (off) by default (docs/walking.md, third round).
    com_height_blend_s : float
        After a stance switch across a step (up or down by at least the
        swing's step threshold, 2.5 cm) the CoM-height target starts at the
        CoM's height above the new plane and reaches its value over this time
        (a half-cosine); 0: at once. The plane through the new, higher stance foot put the CoM
        6.5 cm below its target at the start of single stance (15 cm stairs):
        the PD drove it up at 0.9 m/s and the swing foot, hanging from the
        rising pelvis, fell 10-27 cm behind its spline (docs/walking.md,
        third round).
        Seventh round (docs/walking.md): with 0.2 s the crouch before a step
        up (``step_crouch_gain``) was still being reached at the touchdown, the
        CoM falling at up to 0.2 m/s where the plane through both feet rises,
        and ``L_y`` about the higher new foot came out 3-4 kg m^2/s below the
        MPFC's reset prediction: the MPFC then planned a step to its stance
        foot and the robot stalled at the third riser of the 15 cm x 1 m
        stairs (all 20 trials of the fifth round's benchmark); with 0.1 s all
        three risers were climbed on 6/6 seeds (falls later, in the descent),
        with 0.05 s also 6/6, and with 0.15 s (and the descent settings of
        ``com_height_blend_down_s``) 7 of 12 seeds fell at the top riser.
    com_height_blend_down_s : float or None
        ``com_height_blend_s`` in a stance whose next footstep goes down (by
        at least the swing's step threshold); None: the same. Measured with
        ``com_height_blend_s`` 0.1, ``step_down_crouch_gain`` 1 and
        ``foothold_margin_down_m`` 0.16 (docs/walking.md, seventh round): 0.2
        s took the 15 cm x 1 m stairs from 3/12 to 14/20 but the 15 cm x 0.5 m
        stairs from 11/12 to 1/20 (the foot stepping down lands short, its
        heel on the nosing); 0.15 s 4/10 and 0/10, 0.3 s 1/12.
    com_height_blend_up_s : float or None
        ``com_height_blend_s`` in a stance next to a step up (its footstep or
        its own foot's last step at least the swing's step threshold higher)
        whose next footstep does not go down; None: the same. It makes the
        seventh round's fast blend before and after a step up (0.1 s: the 1 m
        stairs' three risers climbed) without changing the blend next to a
        step down, where ``step_reach_m`` was tuned with 0.2 s.
    step_crouch_gain : float
        While a step up is ahead or was just taken, the CoM-height target is
        lowered by this fraction of the step height (the MPFC keeps H). The
        hip pitch joint is 0.88 m above the sole with the CoM at 0.85 m and the
        leg reaches 0.975 m: across a 15 cm riser the trailing foot left the
        lower tread in double stance. H 0.78 m for the whole walk fixed that
        but failed the 7 N s push test; this lowers the CoM only on steps.
        With 0.5, the blend and the ``"down"`` edge waypoint (the defaults),
        the walks on the 15 cm stairs ended at x 3.0-3.5 m (0.5 m treads) and
        3.7-4.8 m (1 m treads) against 1.8-2.4 and 2.1-2.3 m before, the
        first riser at 1.5 m; curb 3/3 (docs/walking.md, third round).
    step_down_crouch_gain : float
        While the next footstep goes down (by at least the swing's step
        threshold), the CoM-height target is lowered by this fraction of the
        drop. Stepping 15 cm down with the CoM on the plane through both feet
        the swing leg reaches the lower tread at full stretch (hip about 0.96 m
        above it, reach 0.975 m): measured on the 15 cm x 0.5 m stairs its foot
        was 5-7 cm above its spline at the end of swing and landed heel first,
        toe up 25-42 deg (docs/walking.md, fifth round). 0: off.
    step_reach_m : float or None
        When set, the CoM-height target of a single stance next to a step down
        (its next footstep lower, or its own foot just stepped down, by at least
        the swing's step threshold) is capped so that at
        the planned touchdown (the MPFC's predicted CoM at the end of the
        stance) both legs are within this hip-pitch-to-ankle distance: the swing
        leg to the ankle point over its target, the stance leg to its own ankle
        (:func:`reach_limited_com_height`; the legs' full length is 0.94 m).
        Stepping 15 cm down with the CoM on the plane through both feet the
        swing leg reached its full length 0.25 s into the swing with the sole
        7-12 cm above its spline (docs/walking.md, seventh round). None: off;
        default 0.88 with ``step_down_com_weight_gain`` 5: over 20 seeds the
        15 cm x 0.5 m stairs 20/20 (11/20 without), curb 20/20, flat unchanged;
        a narrow optimum (0.86 or 0.90 with gain 5: 17/20; 0.88 with gain 4 or
        6: 16/20, 11/20).
    step_down_com_weight_gain : float
        Factor on the OSC's CoM-height task weight in a single stance whose next
        footstep goes down or whose last one went down (by at least the swing's
        step threshold), and in the double stance after it. The step-down swing
        (0.5 m of travel, a 15 cm drop after the heel clears the nosing) asks for
        55-75 m/s^2 of foot acceleration; the QP then raised the stance foot's
        normal force for the friction the swing leg's yaw reaction needs, and the
        CoM rose 5-8 cm above its target instead of coming down (docs/walking.md,
        seventh round). 1: off; default 5 (with ``step_reach_m`` 0.88); over 20
        seeds of the 0.5 m stairs 3: 17/20, 4: 16/20, 5: 20/20, 6: 11/20, 8: 3/20.
    knee_floor_rad : float or None
        Passed to the OSC (``OscReference.knee_floor_rad``) next to a step down
        (as ``step_reach_m``; also the double stance after such a stance): a
        knee flexed less than this is driven back to it. A leg that landed
        straight on a lower tread stayed straight through the double stance and the next single
        stance (the knee at its 0 limit, the CoM 7-11 cm above its target: at
        full extension the Cartesian tasks cannot shorten the leg; measured,
        docs/walking.md, seventh round). None: off (0.25 with a 0.9 m reach:
        16/20 on the 0.5 m stairs, slower walks).
    step_reach_floor_m : float
        The lowest CoM-height target the reach cap sets (a leg out of reach
        horizontally gives no bound of its own).
    ds_alip_task : bool
        In double stance, also ask the OSC for the ALIP CoM acceleration about
        the virtual CoP moving to the new foot (the MPFC's reset model). Off
        by default: with ``"contact"`` momentum it made flat walking fail
        (0/3 against 3/3 seeds).
    contact_edge_offset_m : float
        Offset of the ALIP contact point from the sole's centre line towards
        its inner edge. A blade foot of non-zero width balances on its inner
        edge in single stance (the stance leg leans in), so its contact line
        is half the sole width inside the foot frame; 0 for a line foot.
    weight_shift_fraction : float
        While standing, the CoM moves this fraction of the way from between
        the feet to the first stance foot (left).
    speed_ramp_mps2 : float
        Rate at which the commanded speed is approached.
    touchdown_min_fraction : float
        Contact in the swing foot before this fraction of ``t_ss_s`` is ignored.
    touchdown_late_s : float
        Time fallback: switch stance this long after the planned touchdown.
        Default 0: the stance switches at the planned end of swing at the
        latest (earlier on a contact after ``touchdown_min_fraction``). With
        0.05 s a late foot prolonged single stance by up to 50 ms the MPFC had
        not planned for (it re-solves with no time left), and the sagittal
        step lengths on flat ground at 0.75 m/s then oscillated with a
        4-step period and a growing amplitude until a fall after 8-10 s
        (9 of 20 benchmark seeds); with 0 the same walks keep their step
        lengths (docs/walking.md, fourth round).
    foothold_window_half_m : float
        Half side of the window of true footholds around the robot (in-process source).
    alip_residual_gain : float
        Feed-forward of the ALIP's measured sagittal momentum residual. In
        single stance (the swing foot off the ground) the walker measures, each
        tick, ``r = dL_y/dt - m g x - u`` (what the ALIP row ``dL_y/dt = m g x +
        u`` leaves out: +6.4 N m on average over a stance on flat ground at
        0.75 m/s, 9-15 N m early in it, measured: the centre of pressure sits
        near the ankle axis, 3.5 cm behind the foot frame the ALIP pivots
        about) from the whole-body centroidal momentum the OSC's dynamics pass
        already computed, and averages it per tick of the stance
        (:class:`~controller_client.alip.SagittalResidual`, weight
        ``alip_residual_alpha`` per stance). Before each MPFC solve the state's
        ``L_y`` gets ``gain`` times the residual's momentum over the stance
        time still to come, so the MPFC's touchdown prediction includes it
        (docs/walking.md, fourth and fifth rounds). With
        ``alip_residual_horizon_gain`` > 0 this adds ``gain`` times that
        momentum *minus* what the MPFC's constant disturbance already predicts
        over the rest of the stance (``d t_remaining``), so the current stance
        is not counted twice. 0: off.
    alip_residual_horizon_gain : float
        The residual's mean over a stance (:meth:`SagittalResidual.mean_moment`)
        times this gain is passed to the MPFC as a constant sagittal moment
        ``d`` in every mode's ALIP prediction (``dL_y/dt = m g x + u + d``,
        ``MPFC.solve(disturbance_moment_nm=(d, 0))``), so the steps after the
        current one are planned with it too. 0: off (the fifth round), the
        default: at 1 the 20-trial benchmark fell on every curb, 0.5 m stair
        and stepping-stone trial (docs/walking.md, sixth round).
    alip_residual_alpha : float
        Weight of the newest stance in the residual's average, in (0, 1].
    stale_after_s, stale_limit_s : float
        Stale-footholds policy (200 ms, 1 s).
    fall_height_m : float
        Pelvis height above the stance foot below which the robot has fallen.
    fall_tilt_rad : float
        Pelvis tilt beyond which the robot has fallen.
    """

    control_rate_hz: float = 1000.0
    mpfc_rate_hz: float = 100.0
    com_height_m: float = 0.85
    stand_time_s: float = 0.6
    weight_shift_fraction: float = 0.8
    contact_edge_offset_m: float = 0.0
    alip_momentum: str = "contact"
    foothold_margin_m: float = 0.11
    foothold_margin_wall_m: float | None = None
    foothold_margin_down_m: float | None = None
    ds_alip_task: bool = False
    swing_pitch: str = "foothold"
    swing_edge_waypoint: str = "down"
    max_step_m: float = 0.0
    com_height_blend_s: float = 0.2
    com_height_blend_down_s: float | None = None
    com_height_blend_up_s: float | None = None
    step_crouch_gain: float = 0.5
    step_down_crouch_gain: float = 0.0
    # seventh round (docs/walking.md): 15 cm x 0.5 m stairs 11/20 -> 20/20, flat and curb 20/20
    step_reach_m: float | None = 0.88
    step_reach_floor_m: float = 0.7
    step_down_com_weight_gain: float = 5.0
    knee_floor_rad: float | None = None
    mpfc_reset_hold: str = "zoh"
    mpfc_stance_width_m: float = 0.33
    mpfc_max_step_length_m: float | None = None
    ds_load_transfer_s: float = 0.066
    alip_residual_gain: float = 1.0
    alip_residual_horizon_gain: float = 0.0
    alip_residual_alpha: float = 0.2
    speed_ramp_mps2: float = 0.5
    touchdown_min_fraction: float = 0.5
    touchdown_late_s: float = 0.0
    foothold_window_half_m: float = 2.5
    stale_after_s: float = 0.2
    stale_limit_s: float = 1.0
    fall_height_m: float = 0.45
    fall_tilt_rad: float = 0.8

    def __post_init__(self) -> None:
        o = "WalkerConfig"
        for name in ("control_rate_hz", "mpfc_rate_hz", "com_height_m", "speed_ramp_mps2",
                     "foothold_window_half_m", "stale_after_s", "stale_limit_s",
                     "fall_height_m", "fall_tilt_rad"):
            check_positive(o, name, getattr(self, name))
        check_nonnegative(o, "stand_time_s", self.stand_time_s)
        check_nonnegative(o, "touchdown_late_s", self.touchdown_late_s)
        check_range(o, "alip_residual_gain", self.alip_residual_gain, 0.0, 2.0)
        check_range(o, "alip_residual_horizon_gain", self.alip_residual_horizon_gain, 0.0, 2.0)
        if not (0.0 < self.alip_residual_alpha <= 1.0):
            raise ConfigError(f"{o}.alip_residual_alpha must be in (0, 1], "
                              f"got {self.alip_residual_alpha!r}")
        check_range(o, "mpfc_stance_width_m", self.mpfc_stance_width_m, 0.0, 1.0)
        check_range(o, "contact_edge_offset_m", self.contact_edge_offset_m, 0.0, 0.1)
        check_range(o, "foothold_margin_m", self.foothold_margin_m, 0.0, 0.5)
        check_nonnegative(o, "max_step_m", self.max_step_m)
        if self.foothold_margin_wall_m is not None:
            check_range(o, "foothold_margin_wall_m", self.foothold_margin_wall_m, 0.0, 0.5)
        if self.foothold_margin_down_m is not None:
            check_range(o, "foothold_margin_down_m", self.foothold_margin_down_m, 0.0, 0.5)
        check_nonnegative(o, "com_height_blend_s", self.com_height_blend_s)
        if self.com_height_blend_down_s is not None:
            check_nonnegative(o, "com_height_blend_down_s", self.com_height_blend_down_s)
        if self.com_height_blend_up_s is not None:
            check_nonnegative(o, "com_height_blend_up_s", self.com_height_blend_up_s)
        check_range(o, "step_crouch_gain", self.step_crouch_gain, 0.0, 1.0)
        check_range(o, "step_down_crouch_gain", self.step_down_crouch_gain, 0.0, 1.0)
        if self.step_reach_m is not None:
            check_range(o, "step_reach_m", self.step_reach_m, 0.3, 2.0)
        check_positive(o, "step_reach_floor_m", self.step_reach_floor_m)
        check_range(o, "step_down_com_weight_gain", self.step_down_com_weight_gain, 1.0, 100.0)
        if self.knee_floor_rad is not None:
            check_range(o, "knee_floor_rad", self.knee_floor_rad, 0.0, 1.5)
        check_choice(o, "alip_momentum", self.alip_momentum, ("com", "contact", "hybrid"))
        check_choice(o, "mpfc_reset_hold", self.mpfc_reset_hold, ("zoh", "foh"))
        if self.mpfc_max_step_length_m is not None:
            check_positive(o, "mpfc_max_step_length_m", self.mpfc_max_step_length_m)
        check_choice(o, "swing_pitch", self.swing_pitch, ("plane", "foothold"))
        check_choice(o, "swing_edge_waypoint", self.swing_edge_waypoint,
                     ("off", "down", "up_down"))
        check_positive(o, "ds_load_transfer_s", self.ds_load_transfer_s)
        check_range(o, "touchdown_min_fraction", self.touchdown_min_fraction, 0.0, 1.0)
        check_range(o, "weight_shift_fraction", self.weight_shift_fraction, 0.0, 1.0)
        ratio = self.control_rate_hz / self.mpfc_rate_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ConfigError(f"{o}: control_rate_hz {self.control_rate_hz} must be an integer "
                              f"multiple of mpfc_rate_hz {self.mpfc_rate_hz}")
        if self.stale_limit_s < self.stale_after_s:
            raise ConfigError(f"{o}: stale_limit_s must be >= stale_after_s")


def foothold_policy(age_s: float, config: WalkerConfig) -> str:
    """``"fresh"`` (age <= 200 ms), ``"stale"`` (keep the last set, up to 1 s) or ``"stop"``.

    >>> cfg = WalkerConfig()
    >>> foothold_policy(0.1, cfg), foothold_policy(0.5, cfg), foothold_policy(1.5, cfg)
    ('fresh', 'stale', 'stop')
    """
    if not age_s <= config.stale_limit_s:  # NaN or inf counts as too old
        return "stop"
    return "fresh" if age_s <= config.stale_after_s else "stale"


def flat_foothold_under(point: np.ndarray, half_size_m: float = 2.0) -> ConvexFoothold:
    """A square horizontal foothold at the height of ``point`` (3,), centred under it."""
    x, y, z = (float(v) for v in point)
    h = half_size_m
    sq = np.array([[x - h, y - h], [x + h, y - h], [x + h, y + h], [x - h, y + h]])
    return ConvexFoothold.from_polygon(sq, normal=(0.0, 0.0, 1.0), offset=z, foothold_id=0)


class FootholdSource(Protocol):
    """Where the walker gets footholds from.

    A source may set ``wants_state = False`` when :meth:`send_state` ignores its
    input (the walker then skips building the ``RobotState`` message, ~0.4 ms per
    MPFC solve); a source without the attribute gets every state.
    """

    def latest(self, now_s: float, robot_xy: np.ndarray
               ) -> tuple[Sequence[ConvexFoothold], float] | None:
        """The newest footholds and their age in seconds, or None when none have arrived."""

    def send_state(self, state: RobotState) -> None:
        """Tell the source where the robot is (the mapping service crops around it)."""


class TerrainFootholds:
    """True footholds of a terrain, in-process (always fresh): the faces in a window.

    ``terrain`` needs ``footholds_in_window(center_xy, half_size_m)`` (``sim.terrain.Terrain``).
    """

    wants_state = False  # send_state ignores its input

    def __init__(self, terrain: object, half_size_m: float = 2.5) -> None:
        self.terrain = terrain
        self.half_size_m = half_size_m
        self._cache_key: tuple[float, float] | None = None
        self._cache: list[ConvexFoothold] = []

    def latest(self, now_s: float, robot_xy: np.ndarray
               ) -> tuple[Sequence[ConvexFoothold], float]:
        # Re-window on a 0.25 m grid so the set (and the MPFC warm start) is stable.
        key = (round(float(robot_xy[0]) * 4) / 4, round(float(robot_xy[1]) * 4) / 4)
        if key != self._cache_key:
            self._cache = list(self.terrain.footholds_in_window(  # type: ignore[attr-defined]
                np.array(key), self.half_size_m))
            self._cache_key = key
        return self._cache, 0.0

    def send_state(self, state: RobotState) -> None:
        """Nothing to tell: the terrain is known in full."""


class ServiceFootholds:
    """Footholds from the mapping service over ``foothold_api``.

    Parameters
    ----------
    receive : callable
        ``receive(timeout_s) -> FootholdSet | None``, e.g. a
        ``foothold_api.transport.FootholdSubscriber.receive_latest``.
    send : callable, optional
        ``send(RobotState)``, e.g. ``foothold_api.transport.StateSender.send``.

    The age of a set is the time since it arrived (walker time) plus its
    ``source_age_s``.
    """

    def __init__(self, receive: Callable[[float], FootholdSet | None],
                 send: Callable[[RobotState], object] | None = None) -> None:
        self._receive = receive
        self._send = send
        self._last: FootholdSet | None = None
        self._arrived_s = 0.0
        self.sets_received = 0

    def latest(self, now_s: float, robot_xy: np.ndarray
               ) -> tuple[Sequence[ConvexFoothold], float] | None:
        fs = self._receive(0.0)
        if fs is not None:
            self._last = fs
            self._arrived_s = now_s
            self.sets_received += 1
        if self._last is None:
            return None
        return self._last.footholds, (now_s - self._arrived_s) + self._last.source_age_s

    def send_state(self, state: RobotState) -> None:
        """Send ``state`` to the service (when a sender was given)."""
        if self._send is not None:
            self._send(state)


def inset_foothold(f: ConvexFoothold, margin_m: float) -> ConvexFoothold | None:
    """``f`` shrunk by ``margin_m`` on every side (None when nothing is left).

    The MPFC treats the foot as a point; a blade foot of half-length ``l``
    placed at that point overhangs by ``l``, so footholds are shrunk by about
    that much (the paper relies on the segmentation margin for this).

    >>> sq = ConvexFoothold.from_polygon([[0, 0], [1, 0], [1, 1], [0, 1]], (0, 0, 1), 0.0)
    >>> round(inset_foothold(sq, 0.1).area_m2, 6)
    0.64
    """
    if margin_m <= 0:
        return f
    from shapely.geometry import Polygon

    poly = Polygon(f.vertices[:, :2]).buffer(-margin_m, join_style=2)
    if poly.is_empty or poly.area < 1e-6 or poly.geom_type != "Polygon":
        return None
    xy = np.asarray(poly.exterior.coords)[:-1]
    if len(xy) < 3:
        return None
    return ConvexFoothold.from_polygon(xy, normal=tuple(f.normal), offset=float(f.offset),
                                       foothold_id=f.foothold_id)


def inset_foothold_by_edge(f: ConvexFoothold, margins_m: Sequence[float]
                           ) -> ConvexFoothold | None:
    """``f`` with its edge ``k`` (from vertex ``k`` to ``k + 1``, counter-clockwise) moved
    inwards by ``margins_m[k]``; None when less than 1 cm^2 is left.

    >>> sq = ConvexFoothold.from_polygon([[0, 0], [1, 0], [1, 1], [0, 1]], (0, 0, 1), 0.0)
    >>> round(inset_foothold_by_edge(sq, [0.1, 0.2, 0.1, 0.1]).area_m2, 6)
    0.56
    """
    from shapely.geometry import Polygon

    xy = np.asarray(f.vertices[:, :2], dtype=np.float64)
    n = len(xy)
    if len(margins_m) != n:
        raise ValueError(f"one margin per edge: {n} edges, {len(margins_m)} margins")
    poly = Polygon(xy)
    big = 10.0 + 4.0 * float(np.abs(xy).max())
    for k in range(n):
        d = float(margins_m[k])
        if d <= 0:
            continue
        a, b = xy[k], xy[(k + 1) % n]
        t = (b - a) / max(float(np.linalg.norm(b - a)), 1e-12)
        inward = np.array([-t[1], t[0]])  # left of a counter-clockwise edge
        p0 = a + d * inward
        keep = Polygon([p0 - big * t, p0 + big * t, p0 + big * t + big * inward,
                        p0 - big * t + big * inward])
        poly = poly.intersection(keep)
        if poly.is_empty:
            return None
    if poly.is_empty or poly.area < 1e-4 or poly.geom_type != "Polygon":
        return None
    out = np.asarray(poly.exterior.coords)[:-1]
    return ConvexFoothold.from_polygon(out, normal=tuple(f.normal), offset=float(f.offset),
                                       foothold_id=f.foothold_id)


def edge_margins(fhs: Sequence[ConvexFoothold], margin_m: float, wall_margin_m: float,
                 probe_m: float = 0.03, min_rise_m: float = 0.025,
                 back_wall_margin_m: float | None = None,
                 heading_xy: np.ndarray | None = None) -> list[list[float]]:
    """Per-edge margins of each foothold: ``wall_margin_m`` for an edge whose outside (a
    point ``probe_m`` beyond its midpoint) lies on another foothold at least ``min_rise_m``
    higher (a riser up next to the edge), else ``margin_m``. With ``back_wall_margin_m``
    and ``heading_xy`` (2,), such an edge whose outward normal points backwards
    (``n . heading < 0``: the back of a tread the robot steps down onto) gets
    ``back_wall_margin_m`` instead."""
    hd = None if heading_xy is None else np.asarray(heading_xy, dtype=np.float64)
    out = []
    for i, f in enumerate(fhs):
        xy = np.asarray(f.vertices[:, :2], dtype=np.float64)
        n = len(xy)
        row = []
        for k in range(n):
            a, b = xy[k], xy[(k + 1) % n]
            t = (b - a) / max(float(np.linalg.norm(b - a)), 1e-12)
            mid = 0.5 * (a + b)
            q = mid + probe_m * np.array([t[1], -t[0]])
            z = float(f.height_at(mid))
            wall = any(j != i and bool(g.contains_xy(q, tol=1e-3))
                       and float(g.height_at(q)) >= z + min_rise_m for j, g in enumerate(fhs))
            if not wall:
                row.append(margin_m)
            elif (back_wall_margin_m is not None and hd is not None
                  and float(t[1] * hd[0] - t[0] * hd[1]) < 0.0):
                row.append(back_wall_margin_m)
            else:
                row.append(wall_margin_m)
        out.append(row)
    return out


def entry_edge(f: ConvexFoothold, start: np.ndarray, target: np.ndarray) -> np.ndarray | None:
    """Where the straight path from ``start`` to ``target`` (3,) enters ``f`` (seen from above).

    Returns the point (3,) on ``f``'s boundary and plane (a stair nosing when ``f``
    is the next tread), or None when ``start`` already lies inside ``f`` or the
    path misses it.

    >>> sq = ConvexFoothold.from_polygon([[1, -1], [2, -1], [2, 1], [1, 1]], (0, 0, 1), 0.15)
    >>> entry_edge(sq, np.zeros(3), np.array([1.5, 0.0, 0.15])).round(3).tolist()
    [1.0, 0.0, 0.15]
    """
    s = np.asarray(start, dtype=np.float64)[:2]
    d = np.asarray(target, dtype=np.float64)[:2] - s
    a, c = np.asarray(f.A, dtype=np.float64), np.asarray(f.c, dtype=np.float64)
    ad = a @ d
    slack = c - a @ s  # >= 0 inside
    if np.all(slack >= 0):
        return None
    t_in, t_out = 0.0, 1.0
    for k in range(len(c)):
        if abs(ad[k]) < 1e-12:
            if slack[k] < 0:
                return None
            continue
        t = slack[k] / ad[k]
        if ad[k] > 0:
            t_out = min(t_out, t)
        else:
            t_in = max(t_in, t)
    if t_in > t_out:
        return None
    xy = s + t_in * d
    return np.array([xy[0], xy[1], float(np.asarray(f.height_at(xy)))])


def clip_to_disc(fhs: Sequence[ConvexFoothold], center_xy: np.ndarray, radius_m: float,
                 n_sides: int = 24) -> list[tuple[int, ConvexFoothold]]:
    """Each foothold cut to the disc of ``radius_m`` around ``center_xy`` (2,), seen from above.

    The disc is the inscribed regular ``n_sides``-gon (so every kept point is within
    ``radius_m``). Returns ``(index in fhs, clipped foothold)`` for those with area left
    (> 1 cm^2); plane and ``foothold_id`` are kept.
    """
    from shapely.geometry import Polygon

    ang = np.linspace(0.0, 2 * math.pi, n_sides, endpoint=False)
    cx, cy = (float(v) for v in center_xy)
    disc = Polygon(np.column_stack([cx + radius_m * np.cos(ang), cy + radius_m * np.sin(ang)]))
    out = []
    for i, f in enumerate(fhs):
        poly = Polygon(f.vertices[:, :2]).intersection(disc)
        if poly.is_empty or poly.area < 1e-4 or poly.geom_type != "Polygon":
            continue
        xy = np.asarray(poly.exterior.coords)[:-1]
        out.append((i, ConvexFoothold.from_polygon(xy, normal=tuple(f.normal),
                                                   offset=float(f.offset),
                                                   foothold_id=f.foothold_id)))
    return out


def least_inclined_plane(step_s: np.ndarray) -> tuple[float, float]:
    """Slopes ``(k_x, k_y)`` of the least-inclined plane through the origin and ``step_s`` (3,).

    Paper section "Center of Mass Reference": ``[[px, py], [-py, px]] k = [pz, 0]``.

    >>> least_inclined_plane(np.array([0.4, 0.0, 0.1]))
    (0.25, 0.0)
    """
    px, py, pz = (float(v) for v in step_s)
    d = px * px + py * py
    if d < 1e-6:
        return 0.0, 0.0
    return pz * px / d, pz * py / d


def reach_limited_com_height(com_xy: np.ndarray, hip_offsets: np.ndarray, ankles: np.ndarray,
                             kx: float, ky: float, reach_m: float) -> float:
    """Largest CoM height above the CoM plane (m) with every leg within ``reach_m``.

    All coordinates are in the stance (yaw) frame relative to the stance contact
    point; the CoM plane is ``z = k_x x + k_y y + h`` (the OSC's CoM-height
    task). Leg ``i``'s hip pitch joint sits at ``c + hip_offsets[i]`` with the CoM
    ``c = (x, y, k_x x + k_y y + h)``; its ankle joint at ``ankles[i]``. The hip
    above the ankle, ``|hip - ankle| <= reach_m`` is ``h <= a_z + sqrt(reach^2 -
    dx^2 - dy^2) - o_z - k_x x - k_y y``.

    Parameters
    ----------
    com_xy : (2,) array
        CoM x, y (m) at the instant checked (the planned touchdown).
    hip_offsets : (k, 3) array
        Each leg's hip pitch joint minus the CoM (m).
    ankles : (k, 3) array
        Each leg's ankle joint at that instant (m).
    kx, ky : float
        Slopes of the CoM plane.
    reach_m : float
        Hip-pitch-to-ankle distance allowed (m, > 0).

    Returns
    -------
    float
        The bound on ``h``; ``-inf`` when a leg is out of reach horizontally.

    Raises
    ------
    ValueError
        On shapes other than (2,), (k, 3), (k, 3), non-finite input or ``reach_m <= 0``.

    >>> reach_limited_com_height(np.zeros(2), np.array([[0.0, 0.0, 0.03]]),
    ...                          np.array([[0.3, 0.0, -0.1]]), 0.0, 0.0, 0.5)
    0.27
    """
    c = np.asarray(com_xy, dtype=np.float64)
    o = np.asarray(hip_offsets, dtype=np.float64)
    a = np.asarray(ankles, dtype=np.float64)
    if c.shape != (2,) or o.ndim != 2 or o.shape[1] != 3 or a.shape != o.shape:
        raise ValueError(f"reach_limited_com_height: shapes (2,), (k, 3), (k, 3) expected, got "
                         f"{c.shape}, {o.shape}, {a.shape}")
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(o)) and np.all(np.isfinite(a))
            and math.isfinite(kx) and math.isfinite(ky)):
        raise ValueError("reach_limited_com_height: input must be finite")
    if not reach_m > 0:
        raise ValueError(f"reach_limited_com_height: reach_m must be > 0, got {reach_m}")
    x, y = float(c[0]), float(c[1])
    best = math.inf
    for (ox, oy, oz), (ax, ay, az) in zip(o.tolist(), a.tolist(), strict=True):
        r2 = reach_m * reach_m - (x + ox - ax) ** 2 - (y + oy - ay) ** 2
        if r2 < 0:
            return -math.inf
        best = min(best, az + math.sqrt(r2) - oz - kx * x - ky * y)
    return best


@dataclass
class Touchdown:
    """A recorded touchdown: time (s), side, foot-frame position (3,) and the MPFC target (3,).

    Time and position are those of the first toe or heel contact; when the
    stance switched on the time fallback with the foot still in the air, of the
    first contact in the double stance that follows (or at its end without one).

    ``settled_time_s``, ``settled_toe`` and ``settled_heel`` (3,): where the
    foot came to rest, the first control tick at or after the first contact
    with both its toe and its heel in contact (the sole flat on what it stands
    on), before that foot next lifts off; None while it has not (or never did:
    a foot left on its toe or heel). A foot pitched at first contact (heel
    first stepping down, 25-42 deg measured) has its frame 3-6 cm above the
    face it then rests on (docs/walking.md, fifth round).
    """

    time_s: float
    side: str
    position: np.ndarray
    target: np.ndarray
    settled_time_s: float | None = None
    settled_toe: np.ndarray | None = None
    settled_heel: np.ndarray | None = None


@dataclass
class WalkLog:
    """What a walk recorded (arrays grow per control tick / per event)."""

    times_s: list[float] = field(default_factory=list)
    base_xyz: list[np.ndarray] = field(default_factory=list)
    com_velocity: list[np.ndarray] = field(default_factory=list)
    touchdowns: list[Touchdown] = field(default_factory=list)
    mpfc_times_ms: list[float] = field(default_factory=list)
    osc_times_ms: list[float] = field(default_factory=list)
    mpfc_failures: int = 0
    osc_failures: int = 0
    fell: bool = False
    fall_time_s: float = math.nan
    policy_counts: dict[str, int] = field(default_factory=dict)
    footholds_seen: dict[int, ConvexFoothold] = field(default_factory=dict)

    def path(self) -> np.ndarray:
        """(n, 3) base positions."""
        return np.array(self.base_xyz) if self.base_xyz else np.zeros((0, 3))


class Walker:
    """The walking controller's state machine (see the module docstring).

    Parameters
    ----------
    osc : BipedOsc
    mpfc : MPFC
    footholds : FootholdSource
    config : WalkerConfig
    swing_config : SwingConfig
    speed_command : callable
        ``speed_command(t_s) -> (vx, vy)`` desired velocity in the yaw frame.
    clock : callable
        Wall clock for the timing statistics only (``time.perf_counter``).
    """

    def __init__(self, osc: BipedOsc, mpfc: MPFC, footholds: FootholdSource,
                 config: WalkerConfig | None = None, swing_config: SwingConfig | None = None,
                 speed_command: Callable[[float], tuple[float, float]] | None = None,
                 clock: Callable[[], float] = time.perf_counter,
                 log: WalkLog | None = None) -> None:
        self.osc = osc
        self.mpfc = mpfc
        self.source = footholds
        self.config = config or WalkerConfig()
        self.swing_config = swing_config or SwingConfig()
        self.speed_command = speed_command or (lambda t: (0.0, 0.0))
        self.clock = clock
        self.log = log if log is not None else WalkLog()
        p = mpfc.params
        self.t_ss, self.t_ds = p.t_ss_s, p.t_ds_s
        self.dt = 1.0 / self.config.control_rate_hz
        self.mpfc_every = round(self.config.control_rate_hz / self.config.mpfc_rate_hz)
        self.phase = "stand"  # "stand" | "single" | "double"
        self.stance = "left"
        self.ticks_in_phase = 0
        self.tick_count = 0
        self.stance_foot = np.zeros(3)
        self.target: np.ndarray | None = None
        self.swing: SwingTrajectory | None = None
        self.swing_start = np.zeros(3)
        self.swing_t0 = 0.0
        self.ankle_u = 0.0
        self.kx = self.ky = 0.0
        self.swing_pitch: float | None = None
        self._pending_touchdown: tuple[str, np.ndarray] | None = None
        self._unsettled: list[Touchdown] = []  # touchdowns whose foot is not yet flat
        self._com_gap0 = 0.0
        self._crouch = 0.0
        self._next_down = False  # the next footstep goes down (set per stance)
        self._next_to_up = False  # this stance's footstep or its own last step goes up
        self._prev_stance_z = 0.0
        #: CoM-height bound from the legs' reach at the planned touchdown (``step_reach_m``).
        self.reach_height_m: float | None = None
        self._stepping_down = False  # this stance's next step goes down or its last went down
        self._leg_joints: dict[str, tuple[int, int]] | None = None
        self._ankle_in_foot: np.ndarray | None = None
        self.yaw = 0.0
        self.heading = 0.0
        self.v_cmd = np.zeros(2)
        self.stopping = False
        #: Per-tick sagittal ALIP residual (``alip_residual_gain``), None when off.
        self.residual: SagittalResidual | None = (
            SagittalResidual(osc.wbm.total_mass_kg, p.gravity_mps2, self.dt,
                             max(1, round(2.0 * self.t_ss / self.dt)),
                             self.config.alip_residual_alpha)
            if self.config.alip_residual_gain > 0 or self.config.alip_residual_horizon_gain > 0
            else None)
        self.last_solution: MPFCSolution | None = None
        #: Sagittal moment (N m) of the last MPFC solve (``alip_residual_horizon_gain``).
        self.last_disturbance_nm = 0.0
        self.last_footholds: Sequence[ConvexFoothold] = ()
        self._state_seq = 0
        self._inset_src: Sequence[ConvexFoothold] | None = None
        self._inset_cache: list[ConvexFoothold] = []
        self._inset_origin: list[ConvexFoothold] = []  # the true foothold of each one planned on
        self._reach_key: tuple[int, float, float] | None = None
        self._reach_cache: list[ConvexFoothold] = []
        self._reach_origin: list[ConvexFoothold] = []
        self._inset_full_origin: list[ConvexFoothold] = []

    # ------------------------------------------------------------------ helpers
    def _foot(self, side: str) -> np.ndarray:
        w = self.osc.wbm
        return w.frame_pose(self.osc.f_foot[side])[:3, 3].copy()

    def _inward(self, side: str) -> np.ndarray:
        """Unit vector (3,) from the ``side`` sole's centre line to its inner edge."""
        r = self.osc.wbm.frame_pose(self.osc.f_foot[side])[:3, :3]
        y = np.array([r[0, 1], r[1, 1], 0.0])
        y /= max(np.linalg.norm(y), 1e-9)
        return -y if side == "left" else y

    def _contact_point(self, side: str) -> np.ndarray:
        """ALIP contact point of a stance foot: see ``contact_edge_offset_m``."""
        return self._foot(side) + self.config.contact_edge_offset_m * self._inward(side)

    def _pelvis_yaw(self) -> float:
        r = self.osc.wbm.frame_pose(self.osc.f_pelvis)[:3, :3]
        return math.atan2(r[1, 0], r[0, 0])

    def alip_state(self) -> np.ndarray:
        """ALIP state ``[x, y, L_x, L_y]`` about the stance foot, in the stance (yaw) frame."""
        w = self.osc.wbm
        r_y = yaw_rotation(self.yaw)
        rel_w = w.com - self.stance_foot
        rel = r_y.T @ rel_w
        l_contact = r_y.T @ w.angular_momentum_about(self.stance_foot)
        l_com = r_y.T @ (w.total_mass_kg * np.cross(rel_w, w.com_velocity))
        mode = self.config.alip_momentum
        if mode == "contact":
            lam = l_contact
        elif mode == "com":
            lam = l_com
        else:  # "hybrid": lateral from the CoM motion, sagittal about the contact
            lam = np.array([l_com[0], l_contact[1], 0.0])
        return np.array([rel[0], rel[1], lam[0], lam[1]])

    def sagittal_x_ly(self) -> tuple[float, float]:
        """``x`` (m) and ``L_y`` (kg m^2/s) of :meth:`alip_state`, from the centroidal
        momentum the last :meth:`WholeBodyModel.set_state` computed (Python floats;
        the per-tick residual's input)."""
        d = self.osc.wbm.data
        cx, cy, cz = d.com[0].tolist()
        hg = d.hg
        mvx, mvy, mvz = hg.linear.tolist()
        p = self.stance_foot
        dx, dy, dz = cx - float(p[0]), cy - float(p[1]), cz - float(p[2])
        lwx = dy * mvz - dz * mvy
        lwy = dz * mvx - dx * mvz
        if self.config.alip_momentum != "com":  # "contact" and "hybrid": L_y about the contact
            ax, ay, _ = hg.angular.tolist()
            lwx += ax
            lwy += ay
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return c * dx + s * dy, c * lwy - s * lwx

    def _track_residual(self, s: RobotSample, res: SagittalResidual) -> None:
        """Record this tick in the sagittal residual (single stance, swing foot in the air)."""
        swing = _other(self.stance)
        if (self.phase != "single" or s.in_contact(f"{swing}_toe")
                or s.in_contact(f"{swing}_heel")):
            res.break_sequence()
            return
        x, ly = self.sagittal_x_ly()
        res.update(self.ticks_in_phase, x, ly, self.ankle_u)

    def _update_speed(self, t_s: float) -> None:
        standing = self.phase == "stand"
        want = (np.zeros(2) if self.stopping or standing
                else np.asarray(self.speed_command(t_s), float))
        if want[0] == self.v_cmd[0] and want[1] == self.v_cmd[1]:  # at the command: dv = 0
            self.v_cmd = want
            return
        dv = want - self.v_cmd
        step = self.config.speed_ramp_mps2 * self.dt
        n = float(np.linalg.norm(dv))
        self.v_cmd = want if n <= step else self.v_cmd + dv * (step / n)

    def robot_state_message(self, t_s: float) -> RobotState:
        """The ``foothold_api.RobotState`` of the current estimate (stamp: robot time)."""
        w = self.osc.wbm
        feet = {s: w.frame_pose(self.osc.f_foot[s]) for s in SIDES}
        base = w.frame_pose(self.osc.f_pelvis)
        v = w.frame_velocity(self.osc.f_pelvis)
        twist = np.concatenate([v[:3], base[:3, :3].T @ v[3:]])
        self._state_seq += 1
        return RobotState(Header(seq=self._state_seq, stamp_ns=max(0, round(t_s * 1e9))),
                          base, twist, feet["left"], feet["right"], stance=self.stance,  # type: ignore[arg-type]
                          left_contact=self.phase != "single" or self.stance == "left",
                          right_contact=self.phase != "single" or self.stance == "right")

    def _footholds(self, t_s: float) -> Sequence[ConvexFoothold]:
        if getattr(self.source, "wants_state", True):
            self.source.send_state(self.robot_state_message(t_s))
        got = self.source.latest(t_s, self.stance_foot[:2])
        fhs: Sequence[ConvexFoothold] = ()
        if got is None:
            mode = "stop"
        else:
            fhs, age = got
            mode = foothold_policy(age, self.config)
        self.log.policy_counts[mode] = self.log.policy_counts.get(mode, 0) + 1
        if mode == "stop" or not fhs:
            if not self.stopping:
                logger.warning("footholds older than %.2f s or missing: planning on the plane "
                               "under the stance foot and stopping", self.config.stale_limit_s)
            self.stopping = True
            return [flat_foothold_under(self.stance_foot)]
        self.stopping = False
        for f in fhs:
            self.log.footholds_seen.setdefault(f.foothold_id, f)
        margin = self.config.foothold_margin_m
        if margin > 0:
            if fhs is not self._inset_src:  # a new set: shrink it once
                cfg = self.config
                wall = margin if cfg.foothold_margin_wall_m is None else cfg.foothold_margin_wall_m
                down = wall if cfg.foothold_margin_down_m is None else cfg.foothold_margin_down_m
                if wall == margin and down == margin:
                    shrunk = [inset_foothold(f, margin) for f in fhs]
                else:
                    heading = np.array([math.cos(self.heading), math.sin(self.heading)])
                    em = edge_margins(fhs, margin, wall, back_wall_margin_m=down,
                                      heading_xy=heading)
                    shrunk = [inset_foothold_by_edge(f, m) for f, m in zip(fhs, em, strict=True)]
                pairs = [(g, f) for g, f in zip(shrunk, fhs, strict=True) if g is not None]
                self._inset_cache = [g for g, _ in pairs]
                self._inset_full_origin = [f for _, f in pairs]
                self._inset_src = fhs
            if self._inset_cache:
                self._inset_origin = self._inset_full_origin
                return self._clip_reach(self._inset_cache)
        self._inset_origin = list(fhs)
        return self._clip_reach(fhs)

    def _clip_reach(self, fhs: Sequence[ConvexFoothold]) -> Sequence[ConvexFoothold]:
        """``fhs`` cut to the disc of radius ``max_step_m`` around the stance foot (see
        :class:`WalkerConfig`); ``_inset_origin`` follows. Unchanged when off or when
        nothing would be left."""
        r = self.config.max_step_m
        if r <= 0:
            return fhs
        key = (id(fhs), round(float(self.stance_foot[0]), 4), round(float(self.stance_foot[1]), 4))
        if key == self._reach_key:
            self._inset_origin = self._reach_origin
            return self._reach_cache
        kept = clip_to_disc(fhs, self.stance_foot[:2], r)
        out = [g for _, g in kept]
        origin = [self._inset_origin[i] for i, _ in kept]
        self._reach_key = key
        if not out:
            out, origin = list(fhs), list(self._inset_origin)
        self._reach_cache = out
        self._reach_origin = origin
        self._inset_origin = origin
        return out

    def _solve_mpfc(self, t_s: float) -> None:
        t_rem = min(max(self.t_ss - self.ticks_in_phase * self.dt, 0.0), self.t_ss)
        fhs = self._footholds(t_s)
        x0 = self.alip_state()
        d_sag = 0.0
        if self.residual is not None:
            cfg = self.config
            if cfg.alip_residual_horizon_gain > 0:
                d_sag = cfg.alip_residual_horizon_gain * self.residual.mean_moment(
                    max(1, round(self.t_ss / self.dt)))
            if cfg.alip_residual_gain > 0:
                x0[3] += cfg.alip_residual_gain * (
                    self.residual.remaining_impulse(self.ticks_in_phase) - d_sag * t_rem)
        self.last_disturbance_nm = d_sag
        t0 = self.clock()
        try:
            sol = self.mpfc.solve(x0, self.stance_foot, self.stance, fhs, self.v_cmd, t_rem,
                                  yaw_rad=self.yaw, disturbance_moment_nm=(d_sag, 0.0))
        except ValueError as exc:
            logger.warning("MPFC rejected its input: %s", exc)
            sol = None
        self.log.mpfc_times_ms.append((self.clock() - t0) * 1e3)
        if not sol:
            self.log.mpfc_failures += 1
            if sol is not None:
                logger.debug("MPFC infeasible: %s", sol.reason)
            return
        self.last_solution = sol
        contact = np.asarray(sol.next_footstep_world, dtype=np.float64)
        self.ankle_u = sol.ankle_torque_now_nm
        step = yaw_rotation(self.yaw).T @ (contact - self.stance_foot)
        # The swing target is the foot frame: the planned contact point minus the edge offset.
        r_y = yaw_rotation(self.yaw)
        swing = _other(self.stance)
        inward = r_y @ np.array([0.0, -1.0 if swing == "left" else 1.0, 0.0])
        self.target = contact - self.config.contact_edge_offset_m * inward
        self.kx, self.ky = least_inclined_plane(step)
        self.swing_pitch = None
        if self.config.swing_pitch == "foothold" and sol.chosen_foothold_indices:
            n = np.asarray(fhs[sol.chosen_foothold_indices[0]].normal, dtype=np.float64)
            n_y = yaw_rotation(self.yaw).T @ n
            # the face's slope along the heading, dz/dx = -n_x / n_z; toe down on a descent
            self.swing_pitch = math.atan2(n_y[0], n_y[2])
        if self.config.step_reach_m is not None:
            self.reach_height_m = self._reach_height(sol, self.config.step_reach_m)
        edge = None
        h = float(self.target[2] - self.swing_start[2])
        thr = self.swing_config.step_height_threshold_m
        mode = self.config.swing_edge_waypoint
        if (mode == "up_down" and h >= thr and sol.chosen_foothold_indices
                and sol.chosen_foothold_indices[0] < len(self._inset_origin)):
            edge = entry_edge(self._inset_origin[sol.chosen_foothold_indices[0]],
                              self.swing_start, self.target)
        elif mode != "off" and h <= -thr:
            # the true foothold the swing foot stands on, and where the path leaves it
            xy = self.swing_start[:2]
            for f in self._inset_origin:
                if (bool(f.contains_xy(xy, tol=0.03))
                        and abs(float(f.height_at(xy)) - float(self.swing_start[2])) < 0.03):
                    edge = entry_edge(f, self.target, self.swing_start)
                    break
        self.swing = SwingTrajectory.plan(self.swing_start, self.target,
                                          self.t_ss - self.swing_t0, self.swing_config, edge)

    def _reach_height(self, sol: MPFCSolution, reach_m: float) -> float | None:
        """:func:`reach_limited_com_height` at the planned touchdown of ``sol``: the CoM
        where the MPFC predicts it at the end of this stance, the hips where they are
        now relative to the CoM, the stance ankle where it is, the swing ankle over the
        target (the foot at ``swing_pitch``); None without a finite prediction."""
        w = self.osc.wbm
        if self._leg_joints is None:
            self._leg_joints = {s: (int(w.model.getJointId(f"{s}_hip_pitch")),
                                    int(w.model.getJointId(f"{s}_ankle_pitch"))) for s in SIDES}
        swing = _other(self.stance)
        omi = w.data.oMi
        if self._ankle_in_foot is None:  # the ankle joint in the foot frame (rigid)
            pose = w.frame_pose(self.osc.f_foot[self.stance])
            ank = np.asarray(omi[self._leg_joints[self.stance][1]].translation)
            self._ankle_in_foot = pose[:3, :3].T @ (ank - pose[:3, 3])
        xy = np.asarray(sol.states[0, -1, :2], dtype=np.float64)
        if self.target is None or not np.all(np.isfinite(xy)):
            return None
        r_y = yaw_rotation(self.yaw)
        com = w.com
        hips = np.array([r_y.T @ (np.asarray(omi[self._leg_joints[s][0]].translation) - com)
                         for s in (swing, self.stance)])
        th = self.swing_pitch or 0.0
        rot = np.array([[math.cos(th), 0.0, math.sin(th)], [0.0, 1.0, 0.0],
                        [-math.sin(th), 0.0, math.cos(th)]])
        swing_ankle = r_y.T @ (self.target - self.stance_foot) + rot @ self._ankle_in_foot
        stance_ankle = r_y.T @ (np.asarray(omi[self._leg_joints[self.stance][1]].translation)
                                - self.stance_foot)
        return reach_limited_com_height(xy, hips, np.array([swing_ankle, stance_ankle]),
                                        self.kx, self.ky, reach_m)

    def _com_height_goal(self) -> float:
        """H less the crouch, capped by the legs' reach when ``step_reach_m`` is set and
        this stance is next to a step down."""
        h = self.config.com_height_m - self._crouch
        if (self._stepping_down and self.reach_height_m is not None
                and self.config.step_reach_m is not None):
            h = min(h, max(self.reach_height_m, self.config.step_reach_floor_m))
        return h

    def _start_single(self, stance: str, t_s: float, elapsed_s: float = 0.0) -> None:
        self.phase = "single"
        self.stance = stance
        self.ticks_in_phase = round(elapsed_s / self.dt)
        self.swing_t0 = self.ticks_in_phase * self.dt
        self.stance_foot = self._contact_point(stance)
        self.swing_start = self._foot(_other(stance))
        self.yaw = self._pelvis_yaw()
        self.target = None
        self.swing = None
        self.swing_pitch = None
        self.reach_height_m = None
        self._solve_mpfc(t_s)
        if self.target is None:  # no plan at all: a reference step in place
            self.target = self.swing_start.copy()
            self.swing = SwingTrajectory.plan(self.swing_start, self.target,
                                              self.t_ss - self.swing_t0, self.swing_config)
        # where the CoM is relative to the new stance's plane (the plane jumps at the switch)
        h_step = float(self.target[2] - self.stance_foot[2])  # > 0: the next step goes up
        h_prev = float(self.stance_foot[2] - self._prev_stance_z)  # > 0: this step went up
        self._prev_stance_z = float(self.stance_foot[2])
        thr = self.swing_config.step_height_threshold_m
        self._stepping_down = -min(h_step, h_prev) >= thr
        rise = max(h_step, h_prev)
        self._crouch = self.config.step_crouch_gain * rise if rise >= thr else 0.0
        self._next_down = -h_step >= thr
        self._next_to_up = rise >= thr
        if self._next_down:
            self._crouch = max(self._crouch, self.config.step_down_crouch_gain * -h_step)
        self._com_gap0 = (self._com_height_goal() - self._com_plane_height()
                          if max(abs(h_step), abs(h_prev)) >= thr else 0.0)

    def _com_plane_height(self) -> float:
        """The CoM's height above the current CoM plane, ``z - k_x x_s - k_y y_s`` (m)."""
        rel = yaw_rotation(self.yaw).T @ (self.osc.wbm.com - self.stance_foot)
        return float(rel[2] - self.kx * rel[0] - self.ky * rel[1])

    def _com_height_reference(self) -> float:
        """H, less the gap found at the start of single stance fading over
        ``com_height_blend_s`` (a half-cosine), so a jump of the CoM plane at a stance
        switch (a step up or down) is not a step in the CoM-height task's error."""
        h = self._com_height_goal()
        tb = self.config.com_height_blend_s
        if self._next_down and self.config.com_height_blend_down_s is not None:
            tb = self.config.com_height_blend_down_s
        elif (self._next_to_up and not self._next_down
              and self.config.com_height_blend_up_s is not None):
            tb = self.config.com_height_blend_up_s
        if tb <= 0 or self.phase != "single":
            return h
        f = min(1.0, self.ticks_in_phase * self.dt / tb)
        return h - self._com_gap0 * 0.5 * (1.0 + math.cos(math.pi * f))

    def _stand_com_target(self) -> np.ndarray:
        """CoM target while standing: shift from between the feet towards the first stance
        foot, so the first step starts near the ALIP's balance point over that foot."""
        mid = 0.5 * (self._foot("left") + self._foot("right"))[:2]
        frac = min(1.0, self.ticks_in_phase * self.dt / max(self.config.stand_time_s, 1e-9))
        shift = self.config.weight_shift_fraction * (self._foot("left")[:2] - mid)
        return mid + frac * shift

    def _log_touchdown(self, td: Touchdown) -> None:
        self.log.touchdowns.append(td)
        self._unsettled.append(td)

    def _settle_touchdowns(self, s: RobotSample) -> None:
        """Fill ``settled_*`` of the touchdowns whose foot is now flat (toe and heel in
        contact); drop those whose foot swings again without having been flat."""
        keep = []
        for td in self._unsettled:
            side = td.side
            if self.phase == "single" and self.stance != side:  # that foot swings again
                continue
            if s.in_contact(f"{side}_toe") and s.in_contact(f"{side}_heel"):
                f_toe, f_heel = self.osc.f_points[side]
                w = self.osc.wbm
                td.settled_time_s = s.time_s
                td.settled_toe = w.frame_pose(f_toe)[:3, 3].copy()
                td.settled_heel = w.frame_pose(f_heel)[:3, 3].copy()
            else:
                keep.append(td)
        self._unsettled = keep

    def _check_fall(self, s: RobotSample) -> bool:
        r = s.base_rotation
        tilt = math.acos(max(-1.0, min(1.0, r[2, 2])))
        low = s.base_position[2] - min(self.stance_foot[2], s.base_position[2])
        return tilt > self.config.fall_tilt_rad or low < self.config.fall_height_m

    # --------------------------------------------------------------------- tick
    def tick(self, s: RobotSample) -> dict[str, float]:
        """One control tick: torques by joint name for the state ``s``."""
        t = s.time_s
        self.osc.wbm.set_from_sample(s)
        if self.residual is not None:
            self._track_residual(s, self.residual)
        self._update_speed(t)
        if self.tick_count == 0:
            self.stance_foot = self._contact_point(self.stance)
            self._prev_stance_z = float(self.stance_foot[2])
            self.yaw = self._pelvis_yaw()
            self.heading = self.yaw
        if self.phase == "stand" and self.ticks_in_phase * self.dt >= self.config.stand_time_s:
            self._start_single("left", t)
        elif self.phase == "single":
            swing_side = _other(self.stance)
            t_sw = self.ticks_in_phase * self.dt
            touched = (s.in_contact(f"{swing_side}_toe") or s.in_contact(f"{swing_side}_heel"))
            late = t_sw >= self.t_ss + self.config.touchdown_late_s
            if (touched and t_sw >= self.config.touchdown_min_fraction * self.t_ss) or late:
                pos = self._foot(swing_side)
                tgt = self.target if self.target is not None else pos
                if touched:
                    self._log_touchdown(Touchdown(t, swing_side, pos, tgt.copy()))
                else:  # time fallback in the air: log where the foot really lands (below)
                    self._pending_touchdown = (swing_side, tgt.copy())
                self.phase = "double"
                self.ticks_in_phase = 0
            elif self.ticks_in_phase % self.mpfc_every == 0 and self.ticks_in_phase > 0:
                self._solve_mpfc(t)
        elif self.phase == "double":
            pend = self._pending_touchdown
            ds_over = self.ticks_in_phase * self.dt >= self.t_ds
            if pend is not None and (ds_over or s.in_contact(f"{pend[0]}_toe")
                                     or s.in_contact(f"{pend[0]}_heel")):
                self._log_touchdown(Touchdown(t, pend[0], self._foot(pend[0]), pend[1]))
                self._pending_touchdown = None
            if ds_over:
                self._start_single(_other(self.stance), t)
        if self._unsettled:
            self._settle_touchdowns(s)
        ref = OscReference(
            stance_side=self.stance, double_stance=self.phase != "single",
            stance_foot=self.stance_foot, com_height_m=self.config.com_height_m,
            com_height_target_m=self._com_height_reference(),
            com_height_weight_scale=(self.config.step_down_com_weight_gain
                                     if self._stepping_down else 1.0),
            knee_floor_rad=self.config.knee_floor_rad if self._stepping_down else None,
            plane_kx=self.kx, plane_ky=self.ky, yaw_rad=self.yaw, yaw_rate_radps=0.0,
            heading_rad=self.heading, swing_pitch_rad=self.swing_pitch,
            swing=self.swing, swing_time_s=self.ticks_in_phase * self.dt - self.swing_t0,
            stance_ankle_torque_nm=self.ankle_u,
            com_xy_target=self._stand_com_target() if self.phase == "stand" else None,
            ds_new_side=_other(self.stance) if self.phase == "double" else None,
            ds_alpha=min(1.0, self.ticks_in_phase * self.dt / self.config.ds_load_transfer_s),
            ds_next_foot=(self._contact_point(_other(self.stance))
                          if self.phase == "double" and self.config.ds_alip_task else None))
        t0 = self.clock()
        tasks, contacts = self.osc.tasks_and_contacts(ref)
        res = self.osc.solve_terms(ref, tasks, contacts)
        self.log.osc_times_ms.append((self.clock() - t0) * 1e3)
        if res.status != "ok":
            self.log.osc_failures += 1
        self.ticks_in_phase += 1
        self.tick_count += 1
        self.log.times_s.append(t)
        self.log.base_xyz.append(s.base_position.copy())
        self.log.com_velocity.append(self.osc.wbm.com_velocity)
        if not self.log.fell and self._check_fall(s):
            self.log.fell = True
            self.log.fall_time_s = t
            logger.info("fall detected at t = %.3f s", t)
        return dict(zip(self.osc.joint_names, res.torques.tolist(), strict=True))


def run_walk(robot: SimulatedRobot, walker: Walker, duration_s: float,
             events: Sequence[tuple[float, Callable[[SimulatedRobot], None]]] = (),
             stop_on_fall: bool = True,
             stop_when: Callable[[RobotSample], bool] | None = None) -> WalkLog:
    """Run ``walker`` on ``robot`` for ``duration_s`` of simulated time.

    Parameters
    ----------
    robot : SimulatedRobot
    walker : Walker
    duration_s : float
    events : sequence of (time_s, callable(robot))
        Applied once when simulated time reaches ``time_s`` (pushes).
    stop_on_fall : bool
    stop_when : callable(RobotSample) -> bool, optional
        End the walk early when it returns True (a goal reached).

    Raises
    ------
    ConfigError
        If the control period is not an integer multiple of the physics step.
    """
    dt_phys = robot.time_step_s
    ratio = (1.0 / walker.config.control_rate_hz) / dt_phys
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ConfigError(f"control period {1 / walker.config.control_rate_hz} s is not an "
                          f"integer multiple of the physics step {dt_phys} s")
    per = round(ratio)
    n_ticks = round(duration_s * walker.config.control_rate_hz)
    pending = sorted(events, key=lambda e: e[0])
    for _ in range(n_ticks):
        s = robot.read_state()
        if stop_when is not None and stop_when(s):
            break
        while pending and s.time_s + 1e-12 >= pending[0][0]:
            pending.pop(0)[1](robot)
        robot.send_torques(walker.tick(s))
        robot.step(per)
        if stop_on_fall and walker.log.fell:
            break
    return walker.log


def walker_mpfc_params(config: WalkerConfig, mass_kg: float, **overrides: Any) -> MPFCParams:
    """The MPFC parameters a walker with ``config`` uses: the robot's mass and the
    config's ``com_height_m`` and ``mpfc_*`` fields, then ``overrides`` (``MPFCParams``
    field names, experiments)."""
    fields: dict[str, Any] = {
        "mass_kg": mass_kg, "com_height_m": config.com_height_m,
        "reset_hold": config.mpfc_reset_hold, "stance_width_m": config.mpfc_stance_width_m,
        "max_step_length_m": config.mpfc_max_step_length_m}
    fields.update(overrides)
    return MPFCParams(**fields)


def make_walker(robot: SimulatedRobot, urdf_xml: str, footholds: FootholdSource, *,
                mass_kg: float, speed_command: Callable[[float], tuple[float, float]],
                config: WalkerConfig | None = None, osc_config: OscConfig | None = None,
                mpfc_params: MPFCParams | None = None, swing_config: SwingConfig | None = None,
                sole_half_size_m: tuple[float, float] = (0.0, 0.0),
                clock: Callable[[], float] = time.perf_counter) -> Walker:
    """Build the OSC, the MPFC and the walker for ``robot`` (a biped with ``sim.biped`` names).

    ``sole_half_size_m``: half length and half width of the sole; both > 0 model
    each stance foot as a flat sole (see :class:`~controller_client.osc.BipedOsc`).
    """
    cfg = config or WalkerConfig()
    params = mpfc_params or walker_mpfc_params(cfg, mass_kg)
    osc = BipedOsc(urdf_xml, robot.joint_names, robot.torque_limits(), osc_config,
                   sole_half_length_m=sole_half_size_m[0],
                   sole_half_width_m=sole_half_size_m[1])
    mpfc = MPFC(params, clock=clock)
    return Walker(osc, mpfc, footholds, cfg, swing_config, speed_command, clock)
