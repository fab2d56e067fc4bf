"""The lockstep flight: world, vehicle, PX4 emulation, renderer, perception, tracker and controller
in one process on simulated time, so that a flight does not depend on how fast the host is
(PX4 SITL's lockstep: the simulator does not advance until the autopilot has consumed the step).

The app is the one ``pipeline.build_app`` assembles (a :class:`~companion.app.FlightApp` with a
:class:`~companion.sim.px4.direct.DirectLink` and a :class:`~companion.clock.SimClock`); this driver
calls it at its rates.  Time advances in physics steps of ``sim.physics_dt_s``; between two steps
the instants that fall there run in time order (ties: camera, perception, control), every instant
on an integer nanosecond grid so that no rounding reorders them:

* physics: the PX4 emulation flies the rotorpy vehicle (attitude loop, modes, offboard loss), the
  scene checks collisions and logs the truth (50 Hz); telemetry reaches the link at
  ``link.telemetry_rate_hz`` (at most once per physics step);
* camera, every ``1 / camera.rate_hz`` (60 Hz in the shipped profiles, the paper's rate): the view is
  rendered and perception starts on it at once (the masked re-feed's box read from the tracker
  then); its detections reach the tracker ``latency`` later -- ``sim.perception_latency_s``
  (default: one camera period), or with ``latency="measured"`` the wall time this host spent on
  that frame divided by ``sim.compute_speedup``.  One perception worker, as on the drone: a frame
  that arrives while it is busy waits, and a newer one replaces it (counted in ``frames_dropped``).
  With the modelled latency the detection itself runs in a worker thread from the camera instant
  to its delivery (nothing reads it before), so the host renders the next frame and steps the
  physics and the control loop meanwhile; its result does not depend on when it runs (the
  tracker's prepare() is exact whatever the predicts do meanwhile), so the flight is the same;
* control, every ``1 / controller.rate_hz``: the app's tick (IMU -> predict -> flight core ->
  setpoint into the emulation); its requests (OFFBOARD, arm, offboard stop) are answered by the
  emulation and reach the core at the next tick.

Pixels are rendered only when something reads them (:mod:`companion.sim.render.camera`).  The
same profile, scenario, seed and latency model give the same report (but its wall-clock fields,
:data:`companion.sim.report.WALL_FIELDS`) and the same frames (``frames_sha256``).
"""

from __future__ import annotations

import heapq
import json
import sys
import time
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

from companion.app import core as C
from companion.app.watchdog import stale_reason
from companion.clock import SimClock
from companion.control.hover import resolve_hover_thrust
from companion.frames import quat_to_rot
from companion.sim.drivers.common import Observer, Prompter, Video, camera_from_profile, sim_profile, write_outputs
from companion.sim.drivers.scene import Scene
from companion.sim.px4.direct import DirectLink
from companion.sim.px4.emulator import Px4Emulator, SensorNoise
from companion.sim.px4.params import OFFBOARD_LOSS_ACTIONS, ParamTable
from companion.sim.render.camera import RenderedCamera
from companion.sim.report import FlightRecord

NS = 1_000_000_000
# tie order of the instants within one nanosecond
_CAMERA, _DELIVER, _CONTROL = 0, 1, 2


class _JsonLines:
    def __init__(self, path: Path):
        self.f = open(path, "w", encoding="utf-8")

    def __call__(self, rec: dict) -> None:
        self.f.write(json.dumps(rec, separators=(",", ":")) + "\n")

    def close(self) -> None:
        self.f.close()


class LockstepFlight:
    """One flight; :meth:`run` -> the report dict."""

    def __init__(self, profile_name: str, scenario: str, *, duration_s: float = 20.0, seed: int = 0,
                 out_dir="sim_out", perception: str = "pipeline", video: bool = True, width: int | None = None,
                 height: int | None = None, latency: str = "model", record_dir: str | None = None,
                 engage_timeout_s: float = 30.0, overrides: dict | None = None, render: str = "auto", echo=print):
        from companion.config import load_profile, profile_to_toml
        from companion.sim.world import scenarios

        if latency not in ("model", "measured"):
            raise ValueError(f"latency must be 'model' or 'measured', not {latency!r}")
        self.scenario, self.seed, self.perception, self.latency = scenario, int(seed), perception, latency
        self.profile_name, self.duration_s, self.engage_timeout_s = profile_name, float(duration_s), engage_timeout_s
        self.echo = echo
        self.out = out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        self.world = world = scenarios.build(scenario, seed)
        base = load_profile(profile_name)
        if overrides:
            base = base.with_overrides(overrides)
        self.prof = prof = sim_profile(base, perception=perception, width=width, height=height,
                                       camera_source="lockstep")
        (out / "profile.toml").write_text(profile_to_toml(prof), encoding="utf-8")
        for p in (out / "track.mp4",):
            if p.exists():
                p.unlink()
        self.clock = SimClock(0.0)
        self.px4_log, self.truth_log = _JsonLines(out / "px4.jsonl"), _JsonLines(out / "truth.jsonl")
        self._build_vehicle_side(prof, world)
        self._build_app_side(prof, world, perception, video, record_dir, render, echo)
        s = prof.sim
        # rates on the nanosecond grid
        self.dt_ns = round(s.physics_dt_s * NS)
        self.ctrl_ns = round(NS / prof.controller.rate_hz)
        self.cam_hz = float(prof.camera.rate_hz)
        self.tel_ns = max(self.dt_ns, round(NS / prof.link.telemetry_rate_hz))
        self.latency_model_s = s.perception_latency_s if s.perception_latency_s is not None else 1.0 / self.cam_hz
        self.speedup = float(s.compute_speedup)
        self.max_age_s = prof.safety.command_max_age_s
        # perception worker
        self._deliveries: list = []  # heap of (t_ns, order, frame, dets or the Future of them)
        self._detect_pool = None  # the modelled-latency detections' thread (started on the first frame)
        self._busy = False
        self._waiting = None
        self._order = 0
        self.frames_dropped = 0
        self.detect_wall_s: list[float] = []
        self.modelled_latency_s: list[float] = []
        self._stop_reason: str | None = None
        self._finished = False

    def _build_vehicle_side(self, prof, world) -> None:
        """The PX4 emulator on the rotorpy body, the scene's truth after each physics step, the link."""
        from companion.sim.vehicle.rotorpy_body import make as make_rotorpy

        s = prof.sim
        vehicle = make_rotorpy({"position_ned_m": [float(x) for x in world.drone_start_ned_m],
                                "yaw_rad": world.drone_start_yaw_rad, "profile": prof})
        params = ParamTable({"COM_OF_LOSS_T": s.offboard_loss_timeout_s,
                             "COM_OBL_RC_ACT": OFFBOARD_LOSS_ACTIONS[s.offboard_loss_action],
                             "MPC_THR_HOVER": prof.sim.hover_thrust_01})
        self.px4 = Px4Emulator(vehicle, params=params, start_mode="POSCTL", start_armed=True,
                               noise=SensorNoise(s.gyro_noise_radps, s.accel_noise_mps2, s.attitude_noise_rad),
                               seed=self.seed, log=self.px4_log)
        self.scene = Scene(world, vehicle, write=self.truth_log)
        self.px4.hooks.append(self.scene.after_physics)
        self.link = DirectLink(self.px4, prof.link, self.clock)

    def _build_app_side(self, prof, world, perception: str, video: bool, record_dir, render: str, echo) -> None:
        """The rendered camera, the app wired to it and the link, its observer, the operator's recorder
        when asked, and the prompter that clicks."""
        from companion.app import FlightApp
        from companion.io.prompt import PromptInbox
        from companion.pipeline import build_app

        out, clock = self.out, self.clock
        pixels = perception != "oracle" or video or bool(record_dir) or render == "all"
        self.camera = RenderedCamera(world, camera_from_profile(prof), seed=self.seed, pixels=pixels)
        self.rec = FlightRecord()
        self.video = Video(out / "track.mp4", prof.camera.rate_hz, lossless=True) if video else None
        self.obs = Observer(self.rec, self.video, clock)
        self.inbox = PromptInbox((prof.camera.width_px, prof.camera.height_px))
        self.app = build_app(prof, camera=self.camera, inbox=self.inbox, observers=[self.obs], link=self.link,
                             clock=clock, app_class=FlightApp)
        self.recorder = None
        if record_dir:
            from companion.operator import attach_operator

            op = attach_operator(self.app, prof.with_overrides({"prompt.liveview_enabled": False}),
                                 record_dir=record_dir, argv=sys.argv)
            self.recorder = op.recorder
        self.prompter = Prompter(self.inbox, self.obs, self.rec, echo, box=not self.camera.pixels)

    # ------------------------------------------------------------------ perception
    def _detect(self, frame, hints):
        t0 = time.perf_counter()
        dets = self.app.stage.detect(frame, hints)
        self.detect_wall_s.append(time.perf_counter() - t0)
        return dets

    def _start_perception(self, frame, t_ns: int) -> None:
        hints = self.app.stage.capture(frame)  # at the camera instant, as before
        if self.latency == "measured":  # the delivery time is this detection's wall time: wait for it
            dets = self._detect(frame, hints)
            lat = self.detect_wall_s[-1] / self.speedup
        else:  # delivered latency_model_s later whatever the host does: detect meanwhile
            if self._detect_pool is None:
                self._detect_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lockstep-detect")
            dets = self._detect_pool.submit(self._detect, frame, hints)
            lat = self.latency_model_s
        self.modelled_latency_s.append(lat)
        self._busy = True
        self._order += 1
        heapq.heappush(self._deliveries, (t_ns + max(0, round(lat * NS)), self._order, frame, dets))

    def _deliver(self, t_ns: int) -> None:
        _t, _o, frame, dets = heapq.heappop(self._deliveries)
        if isinstance(dets, Future):
            dets = dets.result()  # stage.detect never raises (errors are counted)
        if dets is not None:
            self.app.stage.deliver(frame, dets)
        self._busy = False
        if self._waiting is not None:
            frame, self._waiting = self._waiting, None
            self._start_perception(frame, t_ns)

    def _camera(self, t_ns: int) -> None:
        st = self.px4.vehicle.state()
        t = t_ns / NS
        frame, truth = self.camera.grab(t, self.scene.t_world(t), st.position_ned_m, quat_to_rot(st.q_frd_to_ned),
                                        st.omega_frd_radps)
        self.truth_log(truth)
        if not self._busy:
            self._start_perception(frame, t_ns)
        else:
            if self._waiting is not None:
                self.frames_dropped += 1
            self._waiting = frame

    # ------------------------------------------------------------------ control
    def _requests(self, requests, now: float) -> None:
        app, link = self.app, self.link
        for r in requests:
            if isinstance(r, C.StartOffboard):
                res = link.start_offboard()
                app.post(C.OffboardResult(res.ok, res.reason, now))
            elif isinstance(r, C.Arm):
                res = link.arm()
                app.post(C.ArmResult(res.ok, res.reason))
            elif isinstance(r, C.StopOffboard):
                res = link.stop_offboard(r.timeout_s, then=r.then)
                app.post(C.HoldResult(res.ok, res.reason, r.purpose))
            elif isinstance(r, C.Finish):
                self._stop(r.reason, now)
            # CancelStart: nothing in flight (answers are immediate)

    def _stop(self, reason: str, now: float) -> None:
        if self._stop_reason is None:
            self._stop_reason = reason
            if self.rec.end_t_s is None:
                self.rec.end_t_s = now  # the flight window ends here, before the hand-back

    def _control(self, t_ns: int) -> None:
        app, link, rec = self.app, self.link, self.rec
        now = t_ns / NS
        why = stale_reason(now, link.commanding, link.last_sent_t_s, self.max_age_s)  # never, in lockstep
        if why is not None:
            link.disable_commanding()
            app.post(C.WatchdogTrip(why))
            if app.core.engaged:
                link.emergency_stop()
        self._requests(app.tick(now), now)
        app.counters.ticks += 1
        self.prompter.poll(now, app)
        if rec.engaged_t_s is not None and now >= rec.engaged_t_s + self.duration_s:
            self._stop("simulated flight complete", now)
        elif rec.engaged_t_s is None and now > self.engage_timeout_s:
            self._stop(f"no OFFBOARD within {self.engage_timeout_s:g} s", now)

    def _progress(self, now: float, wall_s: float) -> None:
        import numpy as np

        snap = self.app.snapshot()
        rec = self.rec
        st = self.px4.vehicle.state()
        d = float(np.linalg.norm(st.position_ned_m - self.world.target.centre(self.scene.t_world(now))))
        tt = f"t={now - rec.engaged_t_s:5.1f}s" if rec.engaged_t_s is not None else f"start {now:4.1f}s"
        self.echo(f"  {tt} {snap.flight_state:<18} track {snap.track_state:<8} mode {snap.flight_mode:<9} "
                  f"frames {len(rec.processed):5d} dist {d:5.1f} m alt {-st.position_ned_m[2]:4.1f} m "
                  f"speed {np.linalg.norm(st.velocity_ned_mps):4.1f} m/s{' CRASHED' if st.crashed else ''}"
                  f"  ({now / max(wall_s, 1e-9):.2f}x real time)")

    # ------------------------------------------------------------------ the loop
    def run(self) -> dict:
        px4, link, clock = self.px4, self.link, self.clock
        wall0, cpu0 = time.perf_counter(), time.process_time()
        self._announce()
        self._connect()
        t_ns, k_cam, next_ctrl, next_tel = 0, 0, self.ctrl_ns, self.tel_ns
        next_progress = 1.0
        dt = self.dt_ns / NS
        try:
            while self._stop_reason is None:
                horizon = t_ns + self.dt_ns
                k_cam, next_ctrl = self._events_before(horizon, t_ns, k_cam, next_ctrl)
                if self._stop_reason is not None:
                    break
                t_ns = horizon
                t = t_ns / NS
                clock.advance_to(t)
                px4.physics(dt, t)
                px4.check_offboard_loss(t)
                if t_ns >= next_tel:
                    next_tel += self.tel_ns
                    link.publish(px4.measure(t))
                if t >= next_progress:
                    next_progress += 1.0
                    self._progress(t, time.perf_counter() - wall0)
            self._shutdown(clock.now())
        finally:
            self._join_detections()  # (again: a flight that raised)
            self.px4_log({"kind": "stop", "t_s": clock.now()})
            self.px4_log.close()
            self.truth_log.close()
            if self.video is not None:
                self.video.close()
            if self.recorder is not None:
                self.recorder.close()
        wall, self.cpu_s = time.perf_counter() - wall0, time.process_time() - cpu0
        return self._report(wall)

    def _announce(self) -> None:
        self.echo(f"companion sim: LOCKSTEP (simulated time; the host's speed does not change the flight): "
                  f"scenario {self.scenario} (seed {self.seed}), profile {self.profile_name}, perception "
                  f"{self.perception}, camera {self.prof.camera.width_px}x{self.prof.camera.height_px} at "
                  f"{self.cam_hz:g} Hz, perception latency "
                  + (f"measured / {self.speedup:g}" if self.latency == "measured" else f"{self.latency_model_s * 1e3:.1f} ms")
                  + f", flight {self.duration_s:g} s after OFFBOARD")

    def _connect(self) -> None:
        """PX4's first telemetry and its hover thrust to the app, as the real-time app gets them."""
        px4, link, app = self.px4, self.link, self.app
        self.px4_log({"kind": "start", "t_s": 0.0, "mode": px4.mode, "armed": px4.armed})
        link.publish(px4.measure(0.0))
        # the hover thrust: the emulated PX4's MPC_THR_HOVER, unless pinned
        hover = resolve_hover_thrust(self.prof.controller, *link.read_param_float("MPC_THR_HOVER"))
        if hover.warning:
            print(f"companion sim: {hover.warning}", file=sys.stderr, flush=True)
        if hover.value_01 is None:
            raise RuntimeError(hover.error)
        app.apply(app.core.event(0.0, C.LinkReady("autopilot connected (lockstep PX4 emulation)", hover.value_01)))

    def _events_before(self, horizon: int, t_ns: int, k_cam: int, next_ctrl: int) -> tuple[int, int]:
        """Camera frames, detection deliveries and control ticks due before the next physics step, in
        time order (ties: camera, then delivery, then control -- the kinds' order)."""
        while True:
            cam_ns = round(k_cam * NS / self.cam_hz)
            cands = [(cam_ns, _CAMERA), (next_ctrl, _CONTROL)]
            if self._deliveries:
                cands.append((self._deliveries[0][0], _DELIVER))
            te, kind = min(cands)
            if te >= horizon or self._stop_reason is not None:
                return k_cam, next_ctrl
            self.clock.advance_to(max(te, t_ns) / NS)
            if kind == _CAMERA:
                k_cam += 1
                self._camera(te)
            elif kind == _DELIVER:
                self._deliver(te)
            else:
                next_ctrl += self.ctrl_ns
                self._control(te)

    def _shutdown(self, now: float) -> None:
        app = self.app
        reason = self._stop_reason or "stopped"
        if self.rec.end_t_s is None:
            self.rec.end_t_s = now
        for r in app.drain():
            self._requests([r], now)
        for r in app.apply(app.core.shutdown(now, reason)):
            if isinstance(r, C.StopOffboard):
                res = self.link.stop_offboard(r.timeout_s)
                app.handle(C.HoldResult(res.ok, res.reason, r.purpose))
        self.link.close()
        self._join_detections()
        app.stage.close()  # the tracker's pixel helper thread, if the flight started it
        app.apply(app.core.finish(reason))

    def _join_detections(self) -> None:
        """The detection still in flight when the flight ends finishes (undelivered) before the
        perception stage closes."""
        for _t, _o, _f, dets in self._deliveries:
            if isinstance(dets, Future):
                dets.result()
        if self._detect_pool is not None:
            self._detect_pool.shutdown(wait=True)
            self._detect_pool = None

    def _report(self, wall_s: float) -> dict:
        import numpy as np

        rec, app = self.rec, self.app
        t0 = rec.engaged_t_s if rec.engaged_t_s is not None else 0.0
        t1 = rec.end_t_s if rec.end_t_s is not None else self.clock.now()
        n_win = sum(1 for (t, *_r) in rec.processed if t0 <= t <= t1)
        rec.frames_dropped = self.frames_dropped
        sim_s = self.clock.now()
        extra = {
            "clock": "lockstep", "requested_duration_s": self.duration_s,
            "camera_rate_hz": self.cam_hz,
            "perception_rate_hz": round(n_win / (t1 - t0), 2) if t1 > t0 else None,
            "perception_latency_s": self.obs.latency_s(t0, t1),
            "perception_latency_model": "measured" if self.latency == "measured" else "modelled",
            "compute_speedup": self.speedup if self.latency == "measured" else None,
            "real_time_factor": round(sim_s / wall_s, 3) if wall_s > 0 else None,
            # this process's CPU time (all its threads): simulated s per CPU s is the rate on an idle host
            "cpu_s": round(self.cpu_s, 2),
            "simulated_s_per_cpu_s": round(sim_s / self.cpu_s, 3) if self.cpu_s > 0 else None,
            "simulated_s": round(sim_s, 3),
            "frames_sha256": self.camera.sha256,
            "render_pixels": self.camera.pixels,
            "render_ms_mean": round(1e3 * self.camera.render_s / max(self.camera.seq, 1), 2),
            "perception_ms_mean": round(1e3 * float(np.mean(self.detect_wall_s)), 2) if self.detect_wall_s else None,
            "video_frames": self.video.written if self.video else 0, "video_skipped": 0,
            "counters": app.counters.as_dict(),
        }
        rep = write_outputs(self.out, scenario=self.scenario, profile_name=self.profile_name, seed=self.seed,
                            perception=self.perception, prof=self.prof, rec=rec, wall_time_s=wall_s,
                            app_end_state=f"{app.state.value}: {app.last_reason}", extra=extra, echo=self.echo)
        return rep


def fly_lockstep(profile_name: str, scenario: str, **kw) -> dict:
    """One lockstep flight (see :class:`LockstepFlight` for the arguments) -> report dict."""
    return LockstepFlight(profile_name, scenario, **kw).run()


__all__ = ["LockstepFlight", "fly_lockstep"]
