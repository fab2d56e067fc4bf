"""The world around the simulated vehicle, for both flight drivers: the scenario clock, collisions
and the ground-truth records.

Scenario time: t = 0 at the first physics step in OFFBOARD (the target waits for the drone), so a
seed gives the same target path whatever the app's start-up took.  Collisions with the scenario's
bodies and walls are checked every ``truth_period_s`` (50 Hz) and crash the vehicle
(``VehicleState.crashed``); each check writes a ``truth`` record::

    {"kind": "truth", "t_s", "t_world", "mode", "pos", "vel", "q", "omega", "crashed", "on_ground",
     "target_pos", "target_speed", "collision"}
"""

from __future__ import annotations


class Scene:
    def __init__(self, world, vehicle, *, write=None, start_immediately: bool = False, truth_period_s: float = 0.02):
        self.world, self.vehicle = world, vehicle
        self.write = write or (lambda rec: None)
        self.immediate = bool(start_immediately)
        self.truth_period_s = float(truth_period_s)
        self.t_go: float | None = None
        self._last_truth_t = -1.0
        self.last_collision: str | None = None

    def t_world(self, t: float) -> float:
        return 0.0 if self.t_go is None else t - self.t_go

    def after_physics(self, t: float, state, mode: str) -> float:
        """Called after every physics step; -> scenario time."""
        if self.t_go is None and (mode == "OFFBOARD" or self.immediate):
            self.t_go = t
        tw = self.t_world(t)
        if t - self._last_truth_t < self.truth_period_s - 1e-9:
            return tw
        self._last_truth_t = t
        hit = None
        if not state.crashed:
            hit = self.world.collision(state.position_ned_m, tw)
            if hit is not None and hasattr(self.vehicle, "crash"):
                self.vehicle.crash(f"collided with {hit}")
                self.last_collision = hit
        tgt = self.world.target
        self.write({"kind": "truth", "t_s": t, "t_world": tw, "mode": mode,
                    "pos": [round(float(x), 4) for x in state.position_ned_m],
                    "vel": [round(float(x), 4) for x in state.velocity_ned_mps],
                    "q": [round(float(x), 5) for x in state.q_frd_to_ned],
                    "omega": [round(float(x), 4) for x in state.omega_frd_radps],
                    "crashed": bool(state.crashed), "on_ground": bool(state.on_ground),
                    "target_pos": [round(float(x), 4) for x in tgt.centre(tw)],
                    "target_speed": round(tgt.path.speed_at(tw), 3), "collision": hit})
        return tw
