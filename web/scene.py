"""The 3D scene of the viewer: quadrotors, trails, the leader's reference trajectory, target
slots, the neighbour graph.

Everything here is drawn from telemetry snapshots handed in by the render thread
(``web.app``); nothing reads the bus. Vehicles are drawn as *batched* meshes (one message
moves every quadrotor), so a frame costs a handful of websocket messages whatever the swarm
size: body poses, front-rotor poses, target slots, graph lines, and (at a lower rate)
trails and labels. World frame ENU, +z up (Viser's default up direction is +z).
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import viser

from gcs.links.codec import Telemetry
from gcs.links.keys import Role
from gcs.links.status_codec import ServiceStatus

__all__ = ["SwarmScene", "quad_mesh", "LEADER_RGB", "FOLLOWER_RGB"]

log = logging.getLogger(__name__)

LEADER_RGB = (230, 70, 50)
FOLLOWER_RGB = (50, 120, 230)
NOSE_RGB = (255, 190, 40)  # rotor 1 (front), so heading is visible
TARGET_RGB = (40, 190, 90)
REFERENCE_RGB = (240, 150, 30)
GRAPH_RGB = (120, 120, 120)  # an edge's follower end (the agent that reads)
GRAPH_TO_RGB = (225, 225, 225)  # its neighbour end (the agent read), so direction shows

ARM_M = 0.30  # drawn arm length (centre to rotor), larger than life so a formation reads
ROTOR_R_M = 0.11
_MIN_TRAIL_STEP_M = 0.03
_REFERENCE_POINTS = 2000  # the leader's reference trajectory kept so far (2000 x >= 3 cm)


def _box(centre, half) -> tuple[np.ndarray, np.ndarray]:
    c, h = np.asarray(centre, float), np.asarray(half, float)
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return c + corners * h, faces


def _disc(centre, radius: float, half_h: float, n: int = 18) -> tuple[np.ndarray, np.ndarray]:
    a = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    ring = np.stack([radius * np.cos(a), radius * np.sin(a), np.zeros(n)], axis=1)
    c = np.asarray(centre, float)
    top, bot = ring + c + [0, 0, half_h], ring + c - [0, 0, half_h]
    verts = np.vstack([top, bot, c + [0, 0, half_h], c - [0, 0, half_h]])
    ct, cb = 2 * n, 2 * n + 1
    faces = []
    for i in range(n):
        j = (i + 1) % n
        faces += [[ct, i, j], [cb, n + j, n + i], [i, n + i, n + j], [i, n + j, j]]
    return verts, np.array(faces)


def _merge(parts) -> tuple[np.ndarray, np.ndarray]:
    verts, faces, off = [], [], 0
    for v, f in parts:
        verts.append(v)
        faces.append(f + off)
        off += len(v)
    return np.vstack(verts).astype(np.float32), np.vstack(faces).astype(np.uint32)


# rotor centres in body FLU: 1 front (+x), 2 right (-y), 3 back (-x), 4 left (+y)
_ROTORS_FLU = ((ARM_M, 0, 0), (0, -ARM_M, 0), (-ARM_M, 0, 0), (0, ARM_M, 0))


def quad_mesh() -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """(body, nose): the body is a hub, two arms and rotors 2..4; the nose is rotor 1."""
    body = _merge([_box((0, 0, 0), (0.07, 0.07, 0.03)),
                   _box((0, 0, 0), (ARM_M, 0.012, 0.01)),
                   _box((0, 0, 0), (0.012, ARM_M, 0.01))]
                  + [_disc(c, ROTOR_R_M, 0.006) for c in _ROTORS_FLU[1:]])
    nose = _merge([_disc(_ROTORS_FLU[0], ROTOR_R_M, 0.006)])
    return body, nose


@dataclass
class _Track:
    """What the scene remembers of one vehicle between frames."""

    trail: deque = field(default_factory=deque)
    reference: deque = field(default_factory=deque)  # the leader's reference p_r(t) so far
    label: viser.LabelHandle | None = None
    label_text: str = ""
    gizmo: viser.TransformControlsHandle | None = None
    dragging: bool = False
    drag_anchor_enu_m: np.ndarray | None = None  # the slot minus the offset, at drag start


def _mode_text(t: Telemetry) -> str:
    fs = "" if t.failsafe.value == 0 else f" FS:{t.failsafe.name}"
    return f"{t.sysid} {t.mode.name}{' armed' if t.armed else ''}{fs}"


class SwarmScene:
    """Owns the scene nodes. ``update`` runs on the render thread, inside ``server.atomic()``.

    ``on_slot_dropped(sysid, offset_enu_m, client)`` is called (on Viser's thread pool) when
    a follower's target-slot gizmo is released; the panel turns it into SET_OFFSET.
    """

    def __init__(self, server: viser.ViserServer, *, trail_points: int = 120,
                 on_slot_dropped: Callable[[int, tuple[float, float, float], object], None] | None = None
                 ) -> None:
        if trail_points < 2:
            raise ValueError(f"trail_points must be >= 2, got {trail_points}")
        self._server = server
        self._trail_points = trail_points
        self._on_slot_dropped = on_slot_dropped
        self._tracks: dict[int, _Track] = {}
        self._order: tuple[int, ...] = ()
        self._bodies = self._noses = self._targets = None
        self._graph = self._trails = None
        self._body_mesh, self._nose_mesh = quad_mesh()
        self._target_mesh = _disc((0, 0, 0), 0.08, 0.08, 10)
        self._targets_order: tuple[int, ...] = ()
        self.drag_enabled = False
        self._latest: dict[int, Telemetry] = {}
        self.graph_edges: tuple[tuple[int, int], ...] = ()  # (follower, neighbour) drawn now
        sc = server.scene
        sc.set_up_direction("+z")
        server.initial_camera.position = (-5.0, -6.5, 5.0)  # south-west of the origin, above
        server.initial_camera.look_at = (0.0, 0.0, 1.5)
        sc.add_grid("/ground", width=40.0, height=40.0, cell_size=1.0, section_size=5.0,
                    plane="xy", position=(0.0, 0.0, 0.0))
        sc.add_frame("/world_axes", axes_length=1.0, axes_radius=0.02, show_axes=True)
        sc.add_label("/world_axes/e", "E (x)", position=(1.1, 0, 0))
        sc.add_label("/world_axes/n", "N (y)", position=(0, 1.1, 0))
        sc.add_label("/world_axes/u", "Up (z)", position=(0, 0, 1.1))

    # ------------------------------------------------------------ per frame
    def update(self, telem: dict[int, Telemetry], *, slow: bool,
               status: ServiceStatus | None = None) -> None:
        """Draw ``telem`` (latest per sysid). ``slow`` frames also redraw trails and labels.
        ``status``: the service's, whose formation gives the neighbour graph."""
        self._latest = telem
        order = tuple(sorted(telem))
        if order != self._order:
            self._rebuild(order, telem)
        if not order:
            return
        pos = np.array([telem[s].p_enu_m for s in order], dtype=np.float32)
        quat = np.array([telem[s].q_wxyz for s in order], dtype=np.float32)
        self._bodies.batched_positions = pos
        self._bodies.batched_wxyzs = quat
        self._noses.batched_positions = pos
        self._noses.batched_wxyzs = quat
        for s, p in zip(order, pos):
            tr = self._tracks[s].trail
            if not tr or np.linalg.norm(tr[-1] - p) > _MIN_TRAIL_STEP_M:
                tr.append(p.copy())
                while len(tr) > self._trail_points:
                    tr.popleft()
            target = telem[s].target_enu_m
            ref = self._tracks[s].reference
            if telem[s].role is Role.LEADER and target is not None and (
                    not ref or np.linalg.norm(ref[-1] - target) > _MIN_TRAIL_STEP_M):
                ref.append(np.asarray(target, dtype=np.float32))
                while len(ref) > _REFERENCE_POINTS:
                    ref.popleft()
        self._draw_targets(telem)
        self._draw_graph(telem, order, status)
        if slow:
            self._draw_trails(order, telem)
            self._draw_labels(order, telem)
        self._place_gizmos(telem)

    def _rebuild(self, order: tuple[int, ...], telem: dict[int, Telemetry]) -> None:
        """The set of vehicles changed: remake the batched meshes with one instance each."""
        sc = self._server.scene
        for s in set(self._tracks) - set(order):
            tr = self._tracks.pop(s)
            for h in (tr.label, tr.gizmo):
                if h is not None:
                    h.remove()
        for s in order:
            self._tracks.setdefault(s, _Track())
        for h in (self._bodies, self._noses):
            if h is not None:
                h.remove()
        self._order = order
        if not order:
            self._bodies = self._noses = None
            return
        colours = np.array([LEADER_RGB if telem[s].role is Role.LEADER else FOLLOWER_RGB
                            for s in order], dtype=np.uint8)
        pos = np.array([telem[s].p_enu_m for s in order], dtype=np.float32)
        quat = np.array([telem[s].q_wxyz for s in order], dtype=np.float32)
        (bv, bf), (nv, nf) = self._body_mesh, self._nose_mesh
        self._bodies = sc.add_batched_meshes_simple(
            "/quads/bodies", bv, bf, batched_wxyzs=quat, batched_positions=pos,
            batched_colors=colours, lod="off", cast_shadow=False, receive_shadow=False)
        self._noses = sc.add_batched_meshes_simple(
            "/quads/noses", nv, nf, batched_wxyzs=quat, batched_positions=pos,
            batched_colors=NOSE_RGB, lod="off", cast_shadow=False, receive_shadow=False)
        log.info("scene now shows vehicles %s", list(order))

    def _draw_targets(self, telem: dict[int, Telemetry]) -> None:
        ids = tuple(s for s in sorted(telem) if telem[s].target_enu_m is not None)
        if ids != self._targets_order:
            if self._targets is not None:
                self._targets.remove()
                self._targets = None
            self._targets_order = ids
            if ids:
                v, f = self._target_mesh
                colours = np.array([REFERENCE_RGB if telem[s].role is Role.LEADER else TARGET_RGB
                                    for s in ids], dtype=np.uint8)
                self._targets = self._server.scene.add_batched_meshes_simple(
                    "/targets", v.astype(np.float32), f.astype(np.uint32),
                    batched_wxyzs=np.tile(np.float32([1, 0, 0, 0]), (len(ids), 1)),
                    batched_positions=np.zeros((len(ids), 3), np.float32),
                    batched_colors=colours, opacity=0.6, lod="off",
                    cast_shadow=False, receive_shadow=False)
        if self._targets is not None:
            self._targets.batched_positions = np.array(
                [telem[s].target_enu_m for s in ids], dtype=np.float32)

    def _draw_graph(self, telem: dict[int, Telemetry], order: tuple[int, ...],
                    status: ServiceStatus | None) -> None:
        """Neighbour edges (follower, neighbour), each from the follower (dark end) to the
        neighbour it reads (light end). With the service's status: every edge of its
        formation whose two vehicles send telemetry, follower-follower ones included.
        Without: follower -> leader for every follower (the one edge the paper's graph always
        has), which is all that telemetry can tell."""
        if status is not None:
            edges = tuple(e for e in status.edges if e[0] in telem and e[1] in telem)
        else:
            leader = next((s for s in order if telem[s].role is Role.LEADER), None)
            edges = () if leader is None else tuple(
                (s, leader) for s in order if telem[s].role is Role.FOLLOWER)
        self.graph_edges = edges
        if not edges:
            if self._graph is not None:
                self._graph.remove()
                self._graph = None
            return
        pts = np.array([[telem[f].p_enu_m, telem[n].p_enu_m] for f, n in edges], dtype=np.float32)
        if self._graph is None or self._graph.points.shape != pts.shape:
            if self._graph is not None:
                self._graph.remove()
            rgb = np.broadcast_to(np.uint8([GRAPH_RGB, GRAPH_TO_RGB]), (len(edges), 2, 3))
            self._graph = self._server.scene.add_line_segments(
                "/graph", pts, np.ascontiguousarray(rgb), thickness=2.0, thickness_units="screen")
        else:
            self._graph.points = pts

    def _draw_trails(self, order: tuple[int, ...], telem: dict[int, Telemetry]) -> None:
        segs, cols = [], []
        for s in order:
            rgb = LEADER_RGB if telem[s].role is Role.LEADER else FOLLOWER_RGB
            for points, colour in ((self._tracks[s].trail, rgb), (self._tracks[s].reference, REFERENCE_RGB)):
                if len(points) < 2:
                    continue
                a = np.array(points, dtype=np.float32)
                segs.append(np.stack([a[:-1], a[1:]], axis=1))
                cols.append(np.broadcast_to(np.uint8(colour), (len(a) - 1, 2, 3)))
        if not segs:
            return
        pts, rgb = np.concatenate(segs), np.concatenate(cols)
        if self._trails is not None:
            self._trails.remove()
        self._trails = self._server.scene.add_line_segments(
            "/trails", pts, rgb, thickness=1.5, thickness_units="screen")

    def _draw_labels(self, order: tuple[int, ...], telem: dict[int, Telemetry]) -> None:
        for s in order:
            t, tr = telem[s], self._tracks[s]
            text = _mode_text(t)
            p = np.asarray(t.p_enu_m) + (0.0, 0.0, 0.35)
            if tr.label is None:
                tr.label = self._server.scene.add_label(
                    f"/labels/{s}", text, position=p, anchor="bottom-center")
                tr.label_text = text
            else:
                tr.label.position = p
                if text != tr.label_text:
                    tr.label.text = text
                    tr.label_text = text

    # ------------------------------------------------------------ slot dragging
    def _place_gizmos(self, telem: dict[int, Telemetry]) -> None:
        for s, t in telem.items():
            tr = self._tracks.get(s)
            if tr is None or t.role is not Role.FOLLOWER or t.target_enu_m is None:
                continue
            if not self.drag_enabled:
                if tr.gizmo is not None:
                    tr.gizmo.remove()
                    tr.gizmo = None
                continue
            if tr.gizmo is None:
                tr.gizmo = self._server.scene.add_transform_controls(
                    f"/slots/{s}", scale=0.5, disable_rotations=True, depth_test=False,
                    position=t.target_enu_m)
                tr.gizmo.on_update(lambda ev, s=s: self._on_gizmo(s, ev))
            elif not tr.dragging:
                if np.linalg.norm(np.subtract(tr.gizmo.position, t.target_enu_m)) > 0.01:
                    tr.gizmo.position = t.target_enu_m

    def _on_gizmo(self, sysid: int, event) -> None:
        tr = self._tracks.get(sysid)
        if tr is None:
            return
        if event.phase == "start":
            tr.dragging = True
            tr.drag_anchor_enu_m = self.slot_anchor(sysid)
        elif event.phase == "end":
            tr.dragging = False
            anchor, tr.drag_anchor_enu_m = tr.drag_anchor_enu_m, None
            if anchor is None or self._on_slot_dropped is None:
                return
            off = np.asarray(event.target.position, float) - anchor
            self._on_slot_dropped(sysid, tuple(round(float(v), 3) for v in off), event.client)

    def slot_anchor(self, sysid: int) -> np.ndarray | None:
        """The point a follower's offset is measured from (its slot minus its offset), i.e.
        the leader's position: slot = p_leader + d_i (docs/zenoh.md, SET_OFFSET)."""
        leader = next((t for t in self._latest.values() if t.role is Role.LEADER), None)
        return None if leader is None else np.asarray(leader.p_enu_m, float)
