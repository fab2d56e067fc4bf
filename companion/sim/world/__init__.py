"""The simulated world: geometry (:mod:`.geometry`: faces, bodies on seeded paths, the world),
seeded scenarios (:mod:`.scenarios`: ``build(name, seed)``) and their procedural textures
(:mod:`.textures`)."""

from companion.sim.world.geometry import Body, Face, Ground, Path, World, box_faces, prism_faces, rect_face

__all__ = ["Body", "Face", "Ground", "Path", "World", "box_faces", "prism_faces", "rect_face"]
