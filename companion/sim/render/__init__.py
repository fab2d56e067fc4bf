"""Rendering: the synthetic pinhole camera (:mod:`.renderer`), the lockstep driver's camera source
(:mod:`.camera`) and the real-time frame link between processes (:mod:`.frame_link`)."""

from companion.sim.render.renderer import Renderer, RenderResult

__all__ = ["Renderer", "RenderResult"]
