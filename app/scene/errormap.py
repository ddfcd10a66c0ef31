"""The 3-D scene's error map: predicted curiosity beside the model's actual error, drawn in the session's GUI panel
and logged to its rerun recording.

The science is :func:`mpcu.plan.errormap.error_map` (the slice of actions is the scene's, see there); this module
computes it on its own thread when the panel's "Error map" box is ticked (never on the session's thread, so a drag
never waits for it), draws both maps side by side as one image (one colour scale, the palette's curiosity ramp,
tick values on the axes, the colour bar below, your action and MPCu's choice marked on both), and hands each map to
the session's :class:`~app.scene.record.SceneRecorder` (:func:`send_error_map` is what it logs).
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Literal

import numpy as np
import rerun as rr
import viser

from app.palette import CHOSEN_RGB, RGB, USER_RGB, curiosity_colours, hex_colour
from mpcu.checks import NonFiniteError
from mpcu.plan.errormap import ErrorMap, MapAxis, action_grid, error_map
from mpcu.plan.probe import Probe
from mpcu.state import FloatArray

if TYPE_CHECKING:
    from app.scene.record import SceneRecorder

RESOLUTION = (24, 24)
"""Cells of a map in the scene: 576 actions, one MuJoCo batch (about 2 s on two cores for tower2d)."""
MAP_PX = 192
"""Pixels along each map's longer side in the panel's image."""
INK: RGB = (60, 60, 60)
"""Tick values."""
_GLYPHS = {
    "0": ("111", "101", "101", "101", "111"), "1": ("010", "110", "010", "010", "111"),
    "2": ("111", "001", "111", "100", "111"), "3": ("111", "001", "111", "001", "111"),
    "4": ("101", "101", "111", "001", "001"), "5": ("111", "100", "111", "001", "111"),
    "6": ("111", "100", "111", "101", "111"), "7": ("111", "001", "001", "001", "001"),
    "8": ("111", "101", "111", "101", "111"), "9": ("111", "101", "111", "001", "111"),
    "-": ("000", "000", "111", "000", "000"), ".": ("000", "000", "000", "000", "010"),
}
"""A 3 x 5 pixel font for tick values (digits, minus, point): the image needs no font library."""
_SCALE = 2
"""Pixels per font pixel."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class Mark:
    """An action marked on the maps."""

    label: str
    at: tuple[float, float]
    """Where on the map, in the axes' units (:meth:`mpcu.plan.errormap.ActionGrid.locate`)."""
    rgb: RGB
    shape: Literal["plus", "ring"]
    symbol: str
    """The shape as a character, for the text beside the image."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class ErrorMapRecord:
    """One map as the scene showed it, for the session's recording."""

    map: ErrorMap
    model: str
    marks: tuple[Mark, ...]
    summary: str
    """The panel's markdown text (axes, colour scale, Spearman, marks, how long the map took)."""


def map_colours(result: ErrorMap) -> tuple[np.ndarray, np.ndarray, tuple[float, float]]:
    """Both maps as ``[m, n, 3]`` uint8 images (rows: the second axis, top = high; columns: the first axis) on one
    colour scale, and that scale's ``(low, high)`` in log error."""
    values = np.concatenate([result.predicted.reshape(-1), result.actual.reshape(-1)])
    colours = curiosity_colours(values)
    finite = values[np.isfinite(values)]
    scale = (float(finite.min()), float(finite.max())) if finite.size else (float("nan"), float("nan"))
    n, m = result.shape
    images = [np.ascontiguousarray(c.reshape(n, m, 3).transpose(1, 0, 2)[::-1]) for c in np.split(colours, 2)]
    return images[0], images[1], scale


def pixel_of(result: ErrorMap, at: tuple[float, float]) -> tuple[float, float]:
    """``(column, row)`` of a map point in cell units of :func:`map_colours`' images (clamped to the map's edge)."""
    (ax, ay), (n, m) = result.axes, result.shape
    fx = min(max((at[0] - ax.low) / (ax.high - ax.low), 0.0), 1.0)
    fy = min(max((at[1] - ay.low) / (ay.high - ay.low), 0.0), 1.0)
    return fx * n, (1.0 - fy) * m


def marks_of(result: ErrorMap, action: FloatArray | None, chosen: FloatArray | None) -> tuple[Mark, ...]:
    """Your action and MPCu's choice where the map places them (an action with no place there is left out)."""
    out = []
    kinds: tuple[tuple[str, FloatArray | None, RGB, Literal["plus", "ring"], str], ...] = (
        ("your action", action, USER_RGB, "plus", "✚"), ("MPCu's choice", chosen, CHOSEN_RGB, "ring", "◯"))
    for label, value, rgb, shape, symbol in kinds:
        at = None if value is None else result.grid.locate(value)
        if at is not None:
            out.append(Mark(label=label, at=at, rgb=rgb, shape=shape, symbol=symbol))
    return tuple(out)


def _text_width(text: str) -> int:
    return len(text) * 4 * _SCALE - _SCALE


def _draw_text(image: np.ndarray, text: str, x: int, y: int, rgb: RGB = INK) -> None:
    """``text`` (digits, ``-``, ``.``) with its top-left corner at pixel ``(x, y)``; what falls outside is cut."""
    for k, char in enumerate(text):
        glyph = _GLYPHS.get(char)
        if glyph is None:
            continue
        for r, row in enumerate(glyph):
            for c, bit in enumerate(row):
                if bit == "1":
                    top, left = y + r * _SCALE, x + (4 * k + c) * _SCALE
                    image[max(top, 0) : max(top + _SCALE, 0), max(left, 0) : max(left + _SCALE, 0)] = rgb


def _tick(value: float) -> str:
    return f"{value:.0f}" if abs(value) >= 10 or value == round(value) else f"{value:.1f}"


def _draw_mark(image: np.ndarray, x: float, y: float, mark: Mark) -> None:
    """A mark centred at pixel ``(x, y)`` in its colour, with a contrasting outline."""
    h, w = image.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w]
    dx, dy = xx + 0.5 - x, yy + 0.5 - y
    if mark.shape == "plus":
        outline = ((np.abs(dx) <= 7) & (np.abs(dy) <= 2.5)) | ((np.abs(dy) <= 7) & (np.abs(dx) <= 2.5))
        inside = ((np.abs(dx) <= 6) & (np.abs(dy) <= 1)) | ((np.abs(dy) <= 6) & (np.abs(dx) <= 1))
        image[outline], image[inside] = (255, 255, 255), mark.rgb
    else:
        r = np.hypot(dx, dy)
        image[(r >= 3.5) & (r <= 8.5)] = (0, 0, 0)
        image[(r >= 4.5) & (r <= 7.5)] = mark.rgb


def render(result: ErrorMap, marks: Sequence[Mark] = ()) -> np.ndarray:
    """The panel's image ``[height, width, 3]`` uint8: predicted (left) and actual (right) error on one scale, tick
    values of both axes, the colour bar with its ends below, and ``marks`` on both maps."""
    predicted, actual, scale = map_colours(result)
    (ax, ay), (n, m) = result.axes, result.shape
    cell = max(1, MAP_PX // max(n, m))
    map_w, map_h = n * cell, m * cell
    y_ticks = [_tick(ay.high), _tick(ay.low)]
    glyph_h = 5 * _SCALE
    left = max(_text_width(t) for t in y_ticks) + 6
    gap, pad = 18, 10  # pad: a mark on the map's edge stays whole
    bar_h = 8
    width = left + 2 * map_w + gap + pad
    # A blank strip at the bottom: the panel puts its enlarge button over the image's bottom-right corner.
    height = pad + map_h + 4 + glyph_h + 8 + bar_h + 3 + glyph_h + 4 * pad
    image = np.full((height, width, 3), 255, dtype=np.uint8)
    x_ticks = [(ax.low, 0.0), ((ax.low + ax.high) / 2, 0.5), (ax.high, 1.0)]
    for k, colours in enumerate((predicted, actual)):
        x0 = left + k * (map_w + gap)
        image[pad : pad + map_h, x0 : x0 + map_w] = np.repeat(np.repeat(colours, cell, 0), cell, 1)
        for value, f in x_ticks:
            text = _tick(value)
            tx = round(x0 + f * map_w - f * _text_width(text))
            _draw_text(image, text, tx, pad + map_h + 4)
        for mark in marks:
            cx, cy = pixel_of(result, mark.at)
            _draw_mark(image, x0 + cx * cell, pad + cy * cell, mark)
    _draw_text(image, y_ticks[0], left - 4 - _text_width(y_ticks[0]), pad)
    _draw_text(image, y_ticks[1], left - 4 - _text_width(y_ticks[1]), pad + map_h - glyph_h)
    bar_y = pad + map_h + 4 + glyph_h + 8
    ramp = curiosity_colours(np.linspace(0.0, 1.0, 2 * map_w + gap))
    image[bar_y : bar_y + bar_h, left : left + 2 * map_w + gap] = ramp[None]
    if np.isfinite(scale[0]):
        low, high = f"{scale[0]:.1f}", f"{scale[1]:.1f}"
        _draw_text(image, low, left, bar_y + bar_h + 3)
        _draw_text(image, high, left + 2 * map_w + gap - _text_width(high), bar_y + bar_h + 3)
    return image


def _axis_text(axis: MapAxis) -> str:
    return f"{axis.description}, {_tick(axis.low)} to {_tick(axis.high)} {axis.unit}"


def summary(result: ErrorMap, marks: Sequence[Mark], *, model: str, seconds: float) -> str:
    """The markdown beside the image: what the two maps, their axes and colours are, the Spearman, the marks."""
    ax, ay = result.axes
    n, m = result.shape
    _, _, (low, high) = map_colours(result)
    marked = " · ".join(
        f"<span style='color:{hex_colour(k.rgb)}'>{k.symbol}</span> {k.label} "
        f"({k.at[0]:.3g} {ax.unit}, {k.at[1]:.3g} {ay.unit})" for k in marks)
    lines = [
        f"**Left: predicted curiosity · right: the model's actual error** ({result.env}, model `{model}`; "
        f"{n * m} actions simulated in MuJoCo in {seconds:.1f} s)",
        "",
        f"→ {_axis_text(ax)}  ",
        f"↑ {_axis_text(ay)}  ",
        f"Colour: log mean one-step pose error, one scale for both, violet {low:.2f} to yellow {high:.2f}.  ",
        f"Spearman ρ = {result.spearman:.2f}; an object moved in {result.moved.mean():.0%} of the cells.",
    ]
    if marked:
        lines += ["", marked]
    return "\n".join(lines)


def send_error_map(stream: rr.RecordingStream, index: int, record: ErrorMapRecord) -> None:
    """Log one map under ``error_maps/<index>/``: ``predicted`` and ``actual`` as images on the scene's colour
    scale (with the marks as 2-D points over them, in the images' pixel units) and as tensors of the raw log errors
    (dimensions named after the axes), and ``summary``, the panel's text."""
    result = record.map
    root = f"error_maps/{index}"
    predicted, actual, _ = map_colours(result)
    names = [f"{a.name} ({a.unit})" for a in result.axes]
    points = np.asarray([pixel_of(result, k.at) for k in record.marks], dtype=float).reshape(-1, 2)
    for name, image, values in (("predicted", predicted, result.predicted), ("actual", actual, result.actual)):
        stream.log(f"{root}/{name}", rr.Image(image, magnification_filter="Nearest"), static=True)
        stream.log(f"{root}/{name}/values", rr.Tensor(np.asarray(values, dtype=np.float64), dim_names=names),
                   static=True)
        stream.log(f"{root}/{name}/marks", rr.Points2D(points, colors=[k.rgb for k in record.marks],
                                                       labels=[k.label for k in record.marks], radii=0.4),
                   static=True)
    stream.log(f"{root}/summary", rr.TextDocument(record.summary, media_type=rr.MediaType.MARKDOWN), static=True)


class ErrorMapView:
    """A session's error map: the panel's image and text, and the thread that computes maps.

    :meth:`show` is told the session's probe and actions after every load and plan (cheap, from any thread); while
    the panel's box is ticked (:meth:`set_enabled`) the thread computes the map the probe and the slice's centre call
    for, latest wins, and redraws the marks of a map it already has. The thread starts when the box is first ticked
    and stops in :meth:`close`. Two locks: ``_cond`` for what is wanted (the session's thread only ever takes this
    one, for a moment), ``_gui`` for writing the panel (encoding a PNG takes milliseconds).
    """

    def __init__(self, client: viser.ClientHandle, folder: viser.GuiFolderHandle, *,
                 recorder: SceneRecorder | None, resolution: tuple[int, int] = RESOLUTION) -> None:
        self.client = client
        self.recorder = recorder
        self.resolution = resolution
        with folder:
            self.text = client.gui.add_markdown("", visible=False)
            self.image = client.gui.add_image(np.full((8, 8, 3), 255, np.uint8), label="error map", format="png",
                                              visible=False)
        self.maps_done = 0
        """Maps computed (tests wait on it)."""
        self.images_sent = 0
        """Images drawn into the panel (a new map, or new marks on one)."""
        self.map: ErrorMap | None = None
        """The last map computed."""
        self._map_probe: Probe | None = None
        self._seconds = 0.0
        self._cond = threading.Condition()
        self._gui = threading.Lock()
        self._wanted: tuple[Probe, str, FloatArray | None, FloatArray | None] | None = None
        self._pending = False
        self._enabled = False
        self._closed = False
        self._thread: threading.Thread | None = None

    def set_enabled(self, enabled: bool) -> None:
        """Show (computing what is missing) or hide the map; never waits for a computation."""
        with self._cond:
            self._enabled = enabled
            if enabled and self._thread is None and not self._closed:
                self._thread = threading.Thread(target=self._run, daemon=True,
                                                name=f"scene-errormap-{self.client.client_id}")
                self._thread.start()
            self._pending = True
            self._cond.notify()
        if not enabled:
            with self._gui:
                self.text.visible = self.image.visible = False

    def show(self, probe: Probe, *, model: str, action: FloatArray | None = None,
             chosen: FloatArray | None = None) -> None:
        """The session's current layout (``probe``, with model ``model``) and its actions ``[H, A]``: your action
        (a joint plane's centre) and MPCu's choice; ``None`` before the layout's first plan."""
        with self._cond:
            self._wanted = (probe, model, None if action is None else np.array(action, dtype=float),
                            None if chosen is None else np.array(chosen, dtype=float))
            self._pending = True
            self._cond.notify()

    def close(self, *, timeout_s: float = 10.0) -> None:
        """Stop the thread, waiting at most ``timeout_s`` for a map being computed (one past that is dropped when it
        is done: nothing is drawn or recorded after the close)."""
        with self._cond:
            self._closed = True
            self._cond.notify()
            thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=timeout_s)

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._closed and not (self._enabled and self._pending):
                    self._cond.wait()
                if self._closed:
                    return
                self._pending = False
                wanted = self._wanted
            if wanted is None:
                continue
            try:
                self._update(*wanted)
            except Exception as exc:  # a model's NaN, or a bug: said in the panel, the session carries on
                message = str(exc) if isinstance(exc, NonFiniteError) else f"{type(exc).__name__}: {exc}"
                self._set(f"**Error map:** {message}", image=None)

    def _set(self, text: str, *, image: np.ndarray | None, keep_image: bool = False) -> None:
        """Write the panel's text and image (``None``: hidden, unless ``keep_image``), while the box is ticked."""
        with self._gui:
            if not self._enabled or self._closed:
                return
            self.text.content, self.text.visible = text, True
            if image is not None:
                self.image.image = image
                self.images_sent += 1
            self.image.visible = image is not None or (keep_image and self.image.visible)

    def _update(self, probe: Probe, model: str, action: FloatArray | None, chosen: FloatArray | None) -> None:
        grid = action_grid(probe.env, centre_action=action, resolution=(2, 2))  # only to ask where the slice goes
        current = self.map
        if current is None or self._map_probe is not probe or not np.array_equal(current.grid.centre, grid.centre):
            if action is None and grid.centred:
                self._set("The error map goes through your action: it is drawn after this layout's first plan.",
                          image=None)
                return
            n, m = self.resolution
            self._set(f"Computing the error map: {n * m} actions in MuJoCo…", image=None,
                      keep_image=self._map_probe is probe)
            start = time.perf_counter()
            current = error_map(probe.env, probe.models.dynamics, probe.models.curiosity, probe.layout,
                                centre_action=action, resolution=self.resolution)
            self.map, self._map_probe, self._seconds = current, probe, time.perf_counter() - start
            self.maps_done += 1
            with self._cond:
                if self._pending or self._closed:
                    return  # newer actions or another layout are waiting: the next round draws what they want
        marks = marks_of(current, action, chosen)
        text = summary(current, marks, model=model, seconds=self._seconds)
        self._set(text, image=render(current, marks))
        if self.recorder is not None and not self._closed:
            self.recorder.log_error_map(ErrorMapRecord(map=current, model=model, marks=marks, summary=text))
