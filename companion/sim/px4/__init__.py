"""The PX4 emulation: one library (:mod:`.emulator`: modes, offboard rules, failsafes, arming,
the attitude loop (:mod:`.attitude`), telemetry; the parameter table :mod:`.params`) and two
transports: MAVLink for the real-time path (:mod:`.mavlink_peer`, a process: ``python -m
companion.sim.px4``, flags in :mod:`.cli`) and direct calls for the lockstep simulator
(:mod:`.direct`)."""
