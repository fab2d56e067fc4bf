"""Flight drivers: the lockstep simulator and the real-time one (the app over MAVSDK + UDP against the peer process)."""
