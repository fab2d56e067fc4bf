"""JSON Schemas of the flight log's channels (MCAP schema encoding ``jsonschema``, messages ``json``).

The camera channels use Foxglove's own message types, by their registered names, so Foxglove's
Image panel shows the video with the boxes drawn on it: ``foxglove.CompressedImage`` /
``foxglove.RawImage`` and ``foxglove.ImageAnnotations`` (field names and meanings as Foxglove
documents them; bytes are base64 strings, marked ``contentEncoding: base64``, as Foxglove's JSON
encoding requires).  The app's own messages are ``companion.*`` types, one per channel, with units
and frames in the field names.  Written here, in the repository: nothing is fetched at run time.
"""

from __future__ import annotations

import json
from typing import Any

Schema = dict[str, Any]


def _t(kind: str | list[str], desc: str, **kw) -> Schema:
    return {"type": kind, "description": desc, **kw}


def num(desc: str, nullable: bool = False) -> Schema:
    return _t(["number", "null"] if nullable else "number", desc)


def integer(desc: str, nullable: bool = False) -> Schema:
    return _t(["integer", "null"] if nullable else "integer", desc)


def string(desc: str, **kw) -> Schema:
    return _t("string", desc, **kw)


def boolean(desc: str) -> Schema:
    return _t("boolean", desc)


def vec(n: int | None, desc: str, nullable: bool = False) -> Schema:
    """A fixed-length number array; a non-finite element is null."""
    s = _t(["array", "null"] if nullable else "array", desc, items={"type": ["number", "null"]})
    if n is not None:
        s["minItems"] = s["maxItems"] = n
    return s


def obj(title: str, desc: str, props: dict[str, Schema], required: list[str] | None = None) -> Schema:
    s: Schema = {"title": title, "description": desc, "type": "object", "properties": props}
    if required:
        s["required"] = required
    return s


# ---------------------------------------------------------------------- Foxglove's types
def _time(desc: str) -> Schema:
    return {"type": "object", "title": "time", "description": desc,
            "properties": {"sec": {"type": "integer", "minimum": 0},
                           "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}


def _point2(desc: str) -> Schema:
    return obj("foxglove.Point2", desc, {"x": num("x, px"), "y": num("y, px")}, ["x", "y"])


def _color(desc: str) -> Schema:
    return obj("foxglove.Color", desc, {c: num(f"{c} in 0..1") for c in "rgba"}, list("rgba"))


_POINTS_TYPES = [{"title": name, "const": i} for i, name in
                 enumerate(("UNKNOWN", "POINTS", "LINE_LOOP", "LINE_STRIP", "LINE_LIST"))]

POINTS_ANNOTATION = obj("foxglove.PointsAnnotation", "Points on a 2D image", {
    "timestamp": _time("Timestamp of the annotation"),
    "type": {"title": "foxglove.PointsAnnotationType", "description": "How the points are drawn",
             "oneOf": _POINTS_TYPES},
    "points": {"type": "array", "items": _point2("A point"), "description": "Image pixels, origin top-left"},
    "outline_color": _color("Outline colour"),
    "outline_colors": {"type": "array", "items": _color("A colour"), "description": "Per-point / per-segment colours"},
    "fill_color": _color("Fill colour"),
    "thickness": num("Stroke thickness, px"),
}, ["timestamp", "type", "points", "outline_color", "outline_colors", "fill_color", "thickness"])

TEXT_ANNOTATION = obj("foxglove.TextAnnotation", "A text label on a 2D image", {
    "timestamp": _time("Timestamp of the annotation"),
    "position": _point2("Bottom-left of the text, px"),
    "text": string("Text"),
    "font_size": num("Font size, px"),
    "text_color": _color("Text colour"),
    "background_color": _color("Background colour"),
}, ["timestamp", "position", "text", "font_size", "text_color", "background_color"])

CIRCLE_ANNOTATION = obj("foxglove.CircleAnnotation", "A circle on a 2D image", {
    "timestamp": _time("Timestamp of the annotation"),
    "position": _point2("Centre, px"),
    "diameter": num("Diameter, px"),
    "thickness": num("Line thickness, px"),
    "fill_color": _color("Fill colour"),
    "outline_color": _color("Outline colour"),
}, ["timestamp", "position", "diameter", "thickness", "fill_color", "outline_color"])

IMAGE_ANNOTATIONS = obj("foxglove.ImageAnnotations", "Annotations for a 2D image", {
    "timestamp": _time("Timestamp of the image the annotations belong to"),
    "circles": {"type": "array", "items": CIRCLE_ANNOTATION, "description": "Circle annotations"},
    "points": {"type": "array", "items": POINTS_ANNOTATION, "description": "Points annotations"},
    "texts": {"type": "array", "items": TEXT_ANNOTATION, "description": "Text annotations"},
})

COMPRESSED_IMAGE = obj("foxglove.CompressedImage", "A compressed image", {
    "timestamp": _time("Timestamp of the image"),
    "frame_id": string("Frame of reference (the camera's optical frame: +x right, +y down)"),
    "data": string("Compressed image data", contentEncoding="base64"),
    "format": string("Image format: jpeg or png"),
})

RAW_IMAGE = obj("foxglove.RawImage", "A raw image", {
    "timestamp": _time("Timestamp of the image"),
    "frame_id": string("Frame of reference (the camera's optical frame: +x right, +y down)"),
    "width": integer("Width, px"),
    "height": integer("Height, px"),
    "encoding": string("Pixel encoding (bgr8)"),
    "step": integer("Bytes per row"),
    "data": string("Pixel data", contentEncoding="base64"),
})

# ---------------------------------------------------------------------- the app's own messages
T_S = num("The app's clock (monotonic s; simulated s in the lockstep simulator)")
BOX = "x, y, w, h in image px (top-left corner)"
RESULT = obj("companion.TrackerResult", "The tracker's estimate returned by the call", {
    "state": string("idle | tracking | coasting | lost"), "box_xywh_px": vec(4, BOX, nullable=True),
    "frame_seq": integer("Frame of the last update"), "t_s": T_S})

FRAME = obj("companion.Frame", "Every camera frame the app got", {
    "t_s": T_S, "seq": integer("Frame sequence number"), "size_wh_px": vec(2, "Image width, height"),
    "truth_box_xywh_px": vec(4, "The simulator's true box, " + BOX, nullable=True)})

DETECTIONS = obj("companion.Detections", "Every processed frame: the detector's boxes", {
    "t_s": T_S, "frame_seq": integer("Frame sequence number"), "frame_t_s": num("The frame's capture time"),
    "size_wh_px": vec(2, "Image width, height"), "boxes_xywh_px": {"type": "array", "items": vec(4, BOX)},
    "scores": vec(None, "Detection scores, 0..1"), "latency_s": num("Perception latency", nullable=True),
    "mask_box_xywh_px": vec(4, "Box masked in the re-feed, " + BOX, nullable=True),
    "image": boolean("The frame's image is on the camera channel, just before this message"),
    "truth_box_xywh_px": vec(4, "The simulator's true box, " + BOX, nullable=True)})

ESTIMATE = obj("companion.TargetEstimate", "Every tracker estimate (predictions at IMU rate, updates per frame)", {
    "t_s": T_S, "state": string("idle | tracking | coasting | lost"), "box_xywh_px": vec(4, BOX, nullable=True),
    "velocity_pxps": vec(2, "Box centre velocity, px/s", nullable=True), "score": num("Match score", nullable=True),
    "measured_box_xywh_px": vec(4, "Last measured box, " + BOX, nullable=True),
    "frame_seq": integer("Frame of the last update"), "since_update_s": num("Time since the last update", nullable=True)})

ATTITUDE = obj("companion.Attitude", "Every IMU / attitude sample from PX4", {
    "t_s": T_S, "gyro_frd_radps": vec(3, "Body rates p, q, r (FRD), rad/s", nullable=True),
    "q_frd_to_ned": vec(4, "Attitude quaternion w, x, y, z (body FRD to NED)", nullable=True),
    "accel_frd_mps2": vec(3, "Specific force (FRD), m/s^2", nullable=True),
    "z_ned_m": num("PX4's local position z (down; origin where its estimator started)", nullable=True),
    "vz_ned_mps": num("PX4's local velocity z (down)", nullable=True),
    "distance_bottom_m": num("Downward distance sensor, within its valid range", nullable=True),
    "vx_ned_mps": num("PX4's local velocity north", nullable=True),
    "vy_ned_mps": num("PX4's local velocity east", nullable=True)})

COMMAND = obj("companion.AttitudeCommand", "Every attitude + thrust setpoint sent to PX4", {
    "t_s": T_S, "sent_t_s": num("When it was sent"),
    "q_frd_to_ned": vec(4, "Attitude setpoint w, x, y, z (body FRD to NED)", nullable=True),
    "thrust_01": num("Collective thrust, 0..1", nullable=True), "source": string("What produced it"),
    "info": {"type": "object", "description": "The controller's terms"}})

FLIGHT_STATE = obj("companion.FlightState", "Flight state transitions", {
    "t_s": T_S, "old": string("Previous state"), "new": string("New state"), "reason": string("Why")})

PROMPT = obj("companion.Prompt", "Operator prompts", {
    "t_s": T_S, "kind": string("point | box | release"), "x_px": num("Point x", nullable=True),
    "y_px": num("Point y", nullable=True), "box_xywh_px": vec(4, BOX, nullable=True)})

TRACKER_CALL = obj("companion.TrackerCall", "Every tracker call with its result (replay re-issues them in call_seq order)", {
    "op": string("predict | update | select_point | select_box | release | prepare | mask (format /2)"), "t_s": num("Call time", nullable=True),
    "gyro_frd_radps": vec(3, "predict: body rates, rad/s", nullable=True),
    "frame_seq": integer("update / select: the frame's detections", nullable=True),
    "x_px": num("select_point: x"), "y_px": num("select_point: y"),
    "box_xywh_px": vec(4, "select_box / mask: " + BOX, nullable=True),
    "image": boolean("The call got the frame's image"), "result": RESULT,
    "call_seq": integer("The tracker's count when the call took effect: the replay order (format /3; "
                        "absent in /2, whose events are in that order)")})

DROPPED = obj("companion.Dropped", "What the recorder had to drop so far (queue full), per kind",
              {"counts": {"type": "object", "additionalProperties": {"type": "integer"}}})


def encoded(schema: Schema) -> bytes:
    return json.dumps(schema, separators=(",", ":")).encode()
