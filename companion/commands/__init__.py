"""One module per `companion` sub-command; each exposes ``register(subparsers)``.

A module's ``register`` adds its parser and sets ``func`` (``args -> exit code``).  Heavy imports
(torch, cv2, mavsdk) happen inside ``func``, so ``companion --help`` stays fast.
"""

COMMANDS = ("run", "sim", "campaign", "eval", "replay", "bench", "profile", "prompt", "release")
