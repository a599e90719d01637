"""The 3D scene of the viewer: quadrotors, their drop lines and ground shadows, trails, the
leader's reference trajectory, target slots, the neighbour graph.

Everything here is drawn from telemetry snapshots handed in by the render thread
(``web.app``); nothing reads the bus. Each vehicle has its colour (``web.colours``, the
plots' too) on its body, trail, drop line, shadow and slot. Vehicles are drawn as *batched*
meshes (one message moves every quadrotor), so a frame costs a handful of websocket
messages whatever the swarm size: body poses, front-rotor poses, drop lines, shadows,
target slots, graph lines; trails and labels are redrawn at a lower rate, lower still for
a large swarm (every ``n / 20`` slow frames for n vehicles). World frame ENU, +z up
(Viser's default up direction is +z).
"""

from __future__ import annotations

import functools
import logging
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import viser

from gcs.links.wire import Telemetry, WireMode
from gcs.links.wire.status import ServiceStatus
from gcs.links.zenoh.keys import Role
from web.colours import vehicle_rgb
from web.state import shown_failsafe

__all__ = ["SwarmScene", "quad_mesh", "REFERENCE_RGB", "LABEL_ALL_MAX"]

log = logging.getLogger(__name__)

NOSE_RGB = (255, 190, 40)  # rotor 1 (front), so heading is visible
REFERENCE_RGB = (40, 40, 40)  # the leader's reference path and point: dark, no vehicle's colour
GRAPH_RGB = (120, 120, 120)  # an edge's follower end (the agent that reads)
GRAPH_TO_RGB = (225, 225, 225)  # its neighbour end (the agent read), so direction shows

ARM_M = 0.30  # drawn arm length (centre to rotor), larger than life so a formation reads
ROTOR_R_M = 0.11
_MIN_TRAIL_STEP_M = 0.03
_IDENTITY_WXYZ = np.array([1.0, 0.0, 0.0, 0.0], dtype=np.float32)
_SHADOW_Z_M = 0.01  # just above the grid, so it is never hidden in it
_LABEL_STEP_M = 0.02  # a label that moved less is not sent again
LABEL_ALL_MAX = 25  # above this many vehicles, only labels with something to say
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
    """The label: sysid (and "leader"); the mode unless it is the usual armed OFFBOARD of a
    formation flight (labels of a swarm crowd each other); the failsafe if shown."""
    fs = shown_failsafe(t)
    role = " leader" if t.role is Role.LEADER else ""
    usual = t.mode is WireMode.OFFBOARD and t.armed
    mode = "" if usual else f" {t.mode.name}{' armed' if t.armed else ''}"
    return f"{t.sysid}{role}{mode}" + ("" if fs.value == 0 else f" FS:{fs.name}")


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
        self._bodies: viser.BatchedMeshHandle | None = None
        self._noses: viser.BatchedMeshHandle | None = None
        self._shadows: viser.BatchedMeshHandle | None = None
        self._targets: viser.BatchedMeshHandle | None = None
        self._drops: viser.LineSegmentsHandle | None = None
        self._graph: viser.LineSegmentsHandle | None = None
        self._trails: viser.LineSegmentsHandle | None = None
        self._reference: viser.LineSegmentsHandle | None = None
        self._reference_len = 0
        self._ref_cache: np.ndarray | None = None
        self._trail_last: np.ndarray | None = None  # (n, 3) each trail's newest point
        self._body_mesh, self._nose_mesh = quad_mesh()
        self._target_mesh = _disc((0, 0, 0), 0.08, 0.08, 10)
        self._shadow_mesh = _disc((0, 0, 0), 0.22, 0.002, 16)
        self._targets_order: tuple[int, ...] = ()
        self._slow_count = 0
        self.drag_enabled = False
        self._latest: dict[int, Telemetry] = {}
        self.graph_edges: tuple[tuple[int, int], ...] = ()  # (follower, neighbour) drawn now
        self._edge_key: tuple[tuple[int, int], ...] | None = None
        self._edge_idx = np.zeros((0, 2), dtype=np.intp)
        sc = server.scene
        sc.set_up_direction("+z")
        server.initial_camera.position = (-5.0, -6.5, 5.0)  # south-west of the origin, above
        server.initial_camera.look_at = (0.0, 0.0, 1.5)
        sc.add_grid("/ground", width=200.0, height=200.0, cell_size=1.0, section_size=5.0,
                    plane="xy", position=(0.0, 0.0, 0.0))
        sc.add_frame("/world_axes", axes_length=1.0, axes_radius=0.02, show_axes=True)
        sc.add_label("/world_axes/e", "E (x)", position=(1.1, 0, 0))
        sc.add_label("/world_axes/n", "N (y)", position=(0, 1.1, 0))
        sc.add_label("/world_axes/u", "Up (z)", position=(0, 0, 1.1))

    def reference_points(self) -> np.ndarray:
        """The leader's reference path drawn so far, (m, 3) ENU (for the overview camera)."""
        if self._ref_cache is None:
            refs = [np.array(tr.reference, dtype=np.float32) for tr in self._tracks.values() if tr.reference]
            self._ref_cache = np.concatenate(refs) if refs else np.zeros((0, 3), np.float32)
        return self._ref_cache

    # ------------------------------------------------------------ per frame
    def update(self, telem: dict[int, Telemetry], *, slow: bool,
               status: ServiceStatus | None = None, fresh: bool = True) -> None:
        """Draw ``telem`` (latest per sysid). ``slow`` frames may also redraw trails and
        labels (each ``n / 20``-th for n vehicles). ``status``: the service's, whose
        formation gives the neighbour graph. ``fresh``: False when no telemetry changed
        since the last frame (then only a slow frame's redraws happen)."""
        self._latest = telem
        order = tuple(sorted(telem))
        if order != self._order:
            self._rebuild(order, telem)
            fresh = True
        if not order:
            return
        if fresh:
            self._draw_poses(order, telem, status)
        if slow:
            self._slow_count += 1
            if self._slow_count % max(1, len(order) // 20) == 0:
                self._draw_trails(order)
                self._draw_labels(order, telem)
        self._place_gizmos(telem)

    def _draw_poses(self, order: tuple[int, ...], telem: dict[int, Telemetry],
                    status: ServiceStatus | None) -> None:
        pos = np.array([telem[s].p_enu_m for s in order], dtype=np.float32)
        quat = np.array([telem[s].q_wxyz for s in order], dtype=np.float32)
        assert self._bodies is not None and self._noses is not None and self._shadows is not None
        assert self._drops is not None
        self._bodies.batched_positions = pos
        self._bodies.batched_wxyzs = quat
        self._noses.batched_positions = pos
        self._noses.batched_wxyzs = quat
        ground = pos.copy()
        ground[:, 2] = _SHADOW_Z_M
        self._shadows.batched_positions = ground
        self._drops.points = np.stack([pos, ground], axis=1)
        if self._trail_last is None or len(self._trail_last) != len(pos):
            self._trail_last = np.full_like(pos, np.inf)
        moved = np.linalg.norm(pos - self._trail_last, axis=1) > _MIN_TRAIL_STEP_M
        for i in np.flatnonzero(moved):  # only the vehicles that moved a trail step
            tr = self._tracks[order[i]].trail
            tr.append(pos[i].copy())
            while len(tr) > self._trail_points:
                tr.popleft()
        self._trail_last[moved] = pos[moved]
        for s in order:
            target = telem[s].target_enu_m
            if telem[s].role is not Role.LEADER or target is None:
                continue
            ref = self._tracks[s].reference
            if not ref or np.linalg.norm(ref[-1] - target) > _MIN_TRAIL_STEP_M:
                ref.append(np.asarray(target, dtype=np.float32))
                self._ref_cache = None
                while len(ref) > _REFERENCE_POINTS:
                    ref.popleft()
        self._draw_targets(telem)
        self._draw_graph(telem, order, status, pos)

    def _rebuild(self, order: tuple[int, ...], telem: dict[int, Telemetry]) -> None:
        """The set of vehicles changed: remake the batched meshes with one instance each."""
        sc = self._server.scene
        self._ref_cache = self._trail_last = None
        self._edge_key = None
        for s in set(self._tracks) - set(order):
            tr = self._tracks.pop(s)
            for h in (tr.label, tr.gizmo):
                if h is not None:
                    h.remove()
        for s in order:
            self._tracks.setdefault(s, _Track())
        for node in (self._bodies, self._noses, self._shadows, self._drops):
            if node is not None:
                node.remove()
        self._order = order
        if not order:
            self._bodies = self._noses = self._shadows = None
            self._drops = None
            return
        colours = np.array([vehicle_rgb(s) for s in order], dtype=np.uint8)
        pos = np.array([telem[s].p_enu_m for s in order], dtype=np.float32)
        quat = np.array([telem[s].q_wxyz for s in order], dtype=np.float32)
        (bv, bf), (nv, nf) = self._body_mesh, self._nose_mesh
        self._bodies = sc.add_batched_meshes_simple(
            "/quads/bodies", bv, bf, batched_wxyzs=quat, batched_positions=pos,
            batched_colors=colours, lod="off", cast_shadow=False, receive_shadow=False)
        self._noses = sc.add_batched_meshes_simple(
            "/quads/noses", nv, nf, batched_wxyzs=quat, batched_positions=pos,
            batched_colors=NOSE_RGB, lod="off", cast_shadow=False, receive_shadow=False)
        ground = pos.copy()
        ground[:, 2] = _SHADOW_Z_M
        sv, sf = self._shadow_mesh
        self._shadows = sc.add_batched_meshes_simple(
            "/quads/shadows", sv.astype(np.float32), sf.astype(np.uint32),
            batched_wxyzs=np.tile(_IDENTITY_WXYZ, (len(order), 1)),
            batched_positions=ground, batched_colors=colours, opacity=0.45, lod="off",
            cast_shadow=False, receive_shadow=False)
        self._drops = sc.add_line_segments(
            "/quads/drop_lines", np.stack([pos, ground], axis=1),
            np.ascontiguousarray(np.repeat(colours[:, None, :], 2, axis=1)),
            thickness=1.0, thickness_units="screen")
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
                colours = np.array([REFERENCE_RGB if telem[s].role is Role.LEADER else vehicle_rgb(s)
                                    for s in ids], dtype=np.uint8)
                self._targets = self._server.scene.add_batched_meshes_simple(
                    "/targets", v.astype(np.float32), f.astype(np.uint32),
                    batched_wxyzs=np.tile(_IDENTITY_WXYZ, (len(ids), 1)),
                    batched_positions=np.zeros((len(ids), 3), np.float32),
                    batched_colors=colours, opacity=0.6, lod="off",
                    cast_shadow=False, receive_shadow=False)
        if self._targets is not None:
            self._targets.batched_positions = np.array(
                [telem[s].target_enu_m for s in ids], dtype=np.float32)

    def _draw_graph(self, telem: dict[int, Telemetry], order: tuple[int, ...],
                    status: ServiceStatus | None, pos: np.ndarray) -> None:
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
        if edges != self._edge_key:  # index pairs into ``pos``, remade when the edges change
            at = {s: i for i, s in enumerate(order)}
            self._edge_key = edges
            self._edge_idx = np.array([[at[f], at[n]] for f, n in edges], dtype=np.intp).reshape(-1, 2)
        pts = pos[self._edge_idx]
        if self._graph is None or self._graph.points.shape != pts.shape:
            if self._graph is not None:
                self._graph.remove()
            rgb = np.broadcast_to(np.array([GRAPH_RGB, GRAPH_TO_RGB], dtype=np.uint8), (len(edges), 2, 3))
            self._graph = self._server.scene.add_line_segments(
                "/graph", pts, np.ascontiguousarray(rgb), thickness=2.0, thickness_units="screen")
        else:
            self._graph.points = pts

    def _draw_trails(self, order: tuple[int, ...]) -> None:
        segs, cols = [], []
        for s in order:
            points = self._tracks[s].trail
            if len(points) < 2:
                continue
            a = np.array(points, dtype=np.float32)
            segs.append(np.stack([a[:-1], a[1:]], axis=1))
            cols.append(np.broadcast_to(np.array(vehicle_rgb(s), dtype=np.uint8), (len(a) - 1, 2, 3)))
        if segs:
            if self._trails is not None:
                self._trails.remove()
            self._trails = self._server.scene.add_line_segments(
                "/trails", np.concatenate(segs), np.concatenate(cols), thickness=1.5,
                thickness_units="screen")
        ref = self.reference_points()
        if len(ref) >= 2 and len(ref) != self._reference_len:  # only when it grew
            self._reference_len = len(ref)
            if self._reference is not None:
                self._reference.remove()
            self._reference = self._server.scene.add_line_segments(
                "/reference", np.stack([ref[:-1], ref[1:]], axis=1),
                np.broadcast_to(np.array(REFERENCE_RGB, dtype=np.uint8), (len(ref) - 1, 2, 3)).copy(),
                thickness=2.5, thickness_units="screen")

    def _draw_labels(self, order: tuple[int, ...], telem: dict[int, Telemetry]) -> None:
        """A label per vehicle; in a swarm of more than LABEL_ALL_MAX, only the leader's and
        those with something to say (a mode other than armed OFFBOARD, a failsafe)."""
        crowd = len(order) > LABEL_ALL_MAX
        for s in order:
            t, tr = telem[s], self._tracks[s]
            text = _mode_text(t)
            show = not crowd or t.role is Role.LEADER or text != str(s)
            p = np.asarray(t.p_enu_m) + (0.0, 0.0, 0.35)
            if tr.label is None:
                if not show:
                    continue
                tr.label = self._server.scene.add_label(
                    f"/labels/{s}", text, position=p, anchor="bottom-center")
                tr.label_text = text
                continue
            if tr.label.visible != show:
                tr.label.visible = show
            if not show:
                continue
            if np.linalg.norm(np.subtract(tr.label.position, p)) > _LABEL_STEP_M:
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
                tr.gizmo.on_update(functools.partial(self._on_gizmo, s))
            elif not tr.dragging and np.linalg.norm(np.subtract(tr.gizmo.position, t.target_enu_m)) > 0.01:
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
            d = (round(float(off[0]), 3), round(float(off[1]), 3), round(float(off[2]), 3))
            self._on_slot_dropped(sysid, d, event.client)

    def slot_anchor(self, sysid: int) -> np.ndarray | None:
        """The point a follower's offset is measured from (its slot minus its offset), i.e.
        the leader's position: slot = p_leader + d_i (docs/zenoh.md, SET_OFFSET)."""
        leader = next((t for t in self._latest.values() if t.role is Role.LEADER), None)
        return None if leader is None else np.asarray(leader.p_enu_m, float)
