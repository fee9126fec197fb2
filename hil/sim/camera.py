"""A fixed virtual camera in the PyBullet world, and calibration boards to show it.

Rendering uses PyBullet's CPU renderer (``ER_TINY_RENDERER``), so it runs headless anywhere.

Pixel conventions (checked by ``tests/calibration/test_virtual_camera.py``)
-----------------------------------------------------------------------
* Images are ``H x W x 3`` ``uint8`` **BGR** (OpenCV order), row 0 at the top.
* Pixel ``(u, v)`` follows OpenCV: the centre of the top-left pixel is ``(0, 0)``. The tiny
  renderer samples pixel ``i`` (counted from the left, and from the *bottom* before the image
  is returned top row first) at normalized device coordinate ``2 i / W - 1``, i.e. pixel
  centres sit where OpenGL would put pixel edges. :func:`projection_matrix` compensates, so a
  base-frame point lands where ``cv2.projectPoints`` with the same ``K`` puts it (measured
  bias below 0.05 px, see the tests).
* The camera frame is OpenCV's (``x`` right, ``y`` down, ``z`` forward); OpenGL's eye frame is
  ``diag(1, -1, -1)`` of it, which the view matrix applies.
* The world frame of :class:`~policies.world.SimWorld` is the robot base frame, the table top
  the plane ``z = model.table_height`` in it; ``T_base_cam`` is given in that frame. (A robot
  whose table lies off its base's origin, the SO-101 at 30.1 mm, sees its arm, its block and
  its boards where the base frame puts them.)
* Lens distortion (OpenCV's model) is applied to the rendered pinhole image by remapping:
  output pixel ``p`` takes the ideal image at ``undistort(p)``. The ideal image is rendered with
  a margin so that barrel distortion does not pull in black corners.
* ``supersample = s`` renders ``s`` times larger and averages ``s x s`` blocks (``INTER_AREA``),
  which anti-aliases edges; pixel ``u`` of the output covers ``[s u, s u + s)`` of the large
  image, i.e. large-image principal point ``s (c + 0.5) - 0.5``.
"""

from __future__ import annotations

import contextlib
import tempfile
import threading
import weakref
from collections.abc import Iterator
from contextlib import AbstractContextManager, nullcontext
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from calibration.boards import BoardSpec, face_up_board_pose
from calibration.camera import CameraIntrinsics, FloatArray, invert_transform, look_at
from calibration.marker import ToolMarker
from hil.camera import CallableSource, LockstepCamera, ThreadedCamera
from policies.pybullet_import import import_pybullet
from policies.robot import RobotModel
from policies.world import SimWorld

pb = import_pybullet()

_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])
PAPER_THICKNESS = 2e-4
"""Metres a board lying on the table rises above it (:func:`table_board_pose`), so that its
face does not z-fight with the table top in the renderer's depth buffer."""


def projection_matrix(fx: float, fy: float, cx: float, cy: float, width: int, height: int,
                      near: float, far: float) -> FloatArray:
    """OpenGL projection ``(4, 4)`` (row-major here) that reproduces an OpenCV camera matrix
    for pixel centres at integer coordinates (see the module docstring)."""
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * fx / width
    P[0, 2] = 1.0 - 2.0 * cx / width
    P[1, 1] = 2.0 * fy / height
    P[1, 2] = 2.0 * (cy + 1.0) / height - 1.0
    P[2, 2] = -(far + near) / (far - near)
    P[2, 3] = -2.0 * far * near / (far - near)
    P[3, 2] = -1.0
    return P


def _lock_context(lock: threading.Lock | threading.RLock | None) -> AbstractContextManager[object]:
    return lock if lock is not None else nullcontext()


class VirtualCamera:
    """A camera fixed at ``T_base_cam`` (``(4, 4)``, camera pose in the robot base frame) in an
    existing :class:`SimWorld`.

    ``intrinsics`` sets ``K`` and the image size. ``distortion`` (OpenCV coefficients), when
    given, replaces ``intrinsics.dist`` and is applied to the image. ``lock`` is held while
    the world is read, so a camera can render a world that another thread steps (the mock
    robot's ``world_lock``). :attr:`intrinsics` is the truth, distortion included.
    """

    def __init__(self, world: SimWorld, intrinsics: CameraIntrinsics, T_base_cam: npt.ArrayLike,
                 distortion: npt.ArrayLike | None = None,
                 lock: threading.Lock | threading.RLock | None = None, *,
                 supersample: int = 2, near: float = 0.05, far: float = 3.0) -> None:
        if distortion is not None:
            intrinsics = replace(intrinsics, dist=tuple(float(v) for v in np.ravel(distortion)))
        self.world = world
        self.intrinsics = intrinsics
        self.T_base_cam = np.asarray(T_base_cam, dtype=np.float64).copy()
        self.lock = lock
        self.supersample = int(supersample)
        self.near, self.far = near, far
        self._pad = 0
        self._maps: tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]] | None = None
        #: Bodies that follow a link (:class:`SimToolMarker`), moved to it before each render.
        self.attached: list[SimToolMarker] = []
        self._mirror: _RenderProcess | None = None
        if intrinsics.dist and any(abs(v) > 0 for v in intrinsics.dist):
            self._prepare_distortion()

    # -- geometry ----------------------------------------------------------------------------

    @property
    def T_world_cam(self) -> FloatArray:
        # The world frame is the robot's base frame (policies.world); the table top lies at
        # z = table_height in both.
        return self.T_base_cam

    def _prepare_distortion(self) -> None:
        cam = self.intrinsics
        w, h = cam.width, cam.height
        v, u = np.mgrid[0:h, 0:w].astype(np.float64)
        pix = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
        ideal = cv2.undistortPoints(pix, cam.K, cam.dist_array, None, None, cam.K, crit)
        ideal = ideal.reshape(h, w, 2)
        overshoot = max(0.0, -ideal[..., 0].min(), ideal[..., 0].max() - (w - 1),
                        -ideal[..., 1].min(), ideal[..., 1].max() - (h - 1))
        self._pad = int(np.ceil(overshoot)) + 2
        self._maps = ((ideal[..., 0] + self._pad).astype(np.float32),
                      (ideal[..., 1] + self._pad).astype(np.float32))

    # -- rendering ---------------------------------------------------------------------------

    def render_pinhole(self, pad: int = 0) -> npt.NDArray[np.uint8]:
        """The undistorted BGR image, ``pad`` pixels larger on each side (same ``K`` shifted)."""
        cam = self.intrinsics
        s = self.supersample
        w, h = cam.width + 2 * pad, cam.height + 2 * pad
        cx, cy = cam.cx + pad, cam.cy + pad
        W, H = w * s, h * s
        P = projection_matrix(cam.fx * s, cam.fy * s, s * (cx + 0.5) - 0.5,
                              s * (cy + 0.5) - 0.5, W, H, self.near, self.far)
        view = _GL_FROM_CV @ invert_transform(self.T_world_cam)
        mirror = self._mirror
        with _lock_context(self.lock):
            if mirror is not None:
                state = mirror.state_of(self.world)
            else:
                for body in self.attached:
                    body.follow()
                rgba = self._image(W, H, view, P, self.world.client)
        if mirror is not None:
            # Outside the world's lock, in another process: the simulated servos go on.
            rgba = mirror.render(state, W, H, view, P)
        img = np.asarray(rgba, dtype=np.uint8).reshape(H, W, 4)[..., 2::-1]
        if s > 1:
            img = np.asarray(cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA), np.uint8)
        return np.ascontiguousarray(img)

    @staticmethod
    def _image(W: int, H: int, view: FloatArray, P: FloatArray, client: int) -> object:
        _, _, rgba, _, _ = pb.getCameraImage(
            W, H, viewMatrix=view.T.ravel().tolist(), projectionMatrix=P.T.ravel().tolist(),
            renderer=pb.ER_TINY_RENDERER, shadow=0, flags=pb.ER_NO_SEGMENTATION_MASK,
            physicsClientId=client)
        return rgba

    def render_elsewhere(self, markers: list[ToolMarker]) -> None:
        """Render from now on in a child process holding a copy of the world
        (:class:`_RenderProcess`, with ``markers`` on its tool): a render then holds the
        world's lock only while the joint angles and the block pose are read, and never the
        interpreter, for PyBullet's renderer keeps Python's global lock for the whole CPU
        render, which stalls every thread of the process (a mock robot's physics, the
        runner's loop). The copy holds the robot, the table, the block and the markers, not
        boards: cameras that show boards render the world itself."""
        if self._mirror is None:
            self._mirror = _RenderProcess(self.world, markers)

    def close(self) -> None:
        """Stop the render process, if any."""
        if self._mirror is not None:
            self._mirror.close()
            self._mirror = None

    def render(self) -> npt.NDArray[np.uint8]:
        """The camera image, ``(H, W, 3)`` uint8 BGR, lens distortion applied."""
        if self._maps is None:
            return self.render_pinhole()
        ideal = self.render_pinhole(self._pad)
        out = cv2.remap(ideal, self._maps[0], self._maps[1], cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE)
        return np.asarray(out, dtype=np.uint8)


# --------------------------------------------------------------------------------------------
# Boards in the world
# --------------------------------------------------------------------------------------------


class _RenderProcess:
    """A copy of ``world`` in a child process (same robot file, realism and physics settings:
    the same body, table and block; ``markers`` on its tool), never stepped: each render sends
    it the joint angles and the block pose and gets the image back."""

    def __init__(self, world: SimWorld, markers: list[ToolMarker]) -> None:
        import multiprocessing

        # spawn, not fork: the parent has threads and a PyBullet client of its own.
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_render_worker, name="fkdrl-render", daemon=True,
                                 args=(child, world.model, world.config, world.realism,
                                       markers))
        self._proc.start()
        child.close()
        # Wait until the copy is built (an import of PyBullet and a world: seconds), so that
        # the first frame asked for is not late by that much.
        if not self._conn.poll(120.0) or self._conn.recv() != "ready":
            self.close()
            raise RuntimeError("the render process did not start")

    @staticmethod
    def state_of(world: SimWorld) -> tuple[list[float], tuple[object, object]]:
        """Joint angles and block pose of ``world`` (read under its lock)."""
        c = world.client
        q = [st[0] for st in pb.getJointStates(world.robot, world.joint_indices,
                                               physicsClientId=c)]
        return q, pb.getBasePositionAndOrientation(world.block, physicsClientId=c)

    def render(self, state: tuple[list[float], tuple[object, object]], W: int, H: int,
               view: FloatArray, P: FloatArray) -> object:
        self._conn.send((state, W, H, view, P))
        result = self._conn.recv()
        if isinstance(result, str):
            raise RuntimeError(f"render process failed: {result}")
        return result

    def close(self) -> None:
        with contextlib.suppress(OSError, EOFError, BrokenPipeError):
            self._conn.send(None)
        self._proc.join(timeout=5.0)
        if self._proc.is_alive():
            self._proc.terminate()
        self._conn.close()


def _render_worker(conn: object, model: RobotModel, config: object, realism: object,
                   markers: list[ToolMarker]) -> None:
    from multiprocessing.connection import Connection

    assert isinstance(conn, Connection)
    world = SimWorld(model, config, realism)  # type: ignore[arg-type]
    bodies = [SimToolMarker(world, m) for m in markers]
    conn.send("ready")
    try:
        while True:
            msg = conn.recv()
            if msg is None:
                return
            (q, (pos, quat)), W, H, view, P = msg
            try:
                for j, angle in zip(world.joint_indices, q, strict=True):
                    pb.resetJointState(world.robot, j, angle, 0.0, physicsClientId=world.client)
                pb.resetBasePositionAndOrientation(world.block, pos, quat,
                                                   physicsClientId=world.client)
                for b in bodies:
                    b.follow()
                conn.send(np.asarray(VirtualCamera._image(W, H, view, P, world.client),
                                     np.uint8))
            except Exception as err:  # the parent raises it
                conn.send(f"{type(err).__name__}: {err}")
    except (EOFError, OSError):
        return  # the parent went away
    finally:
        world.close()


class SimBoard:
    """A printed board as a flat textured quad in the world; move it with :meth:`set_pose`.

    ``T_base_board`` is the board frame (see :mod:`calibration.boards`) in the base frame; the
    printed face is on the side its ``z`` axis points away from.
    """

    def __init__(self, world: SimWorld, board: BoardSpec, T_base_board: npt.ArrayLike,
                 lock: threading.Lock | threading.RLock | None = None,
                 px_per_square: int = 64) -> None:
        self.world = world
        self.board = board
        self.lock = lock
        img, (x0, y0, x1, y1) = board.image(px_per_square=px_per_square)
        self._tmp = tempfile.TemporaryDirectory(prefix="fkdrl-board-")
        tex_path = Path(self._tmp.name) / "board.png"
        cv2.imwrite(str(tex_path), cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
        # Two triangles in the board plane; the normal is -z (towards the viewer). PyBullet's
        # texture v coordinate runs from the bottom row of the image (v = 0) to the top (v = 1).
        verts = [[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]]
        uvs = [[0.0, 1.0], [1.0, 1.0], [1.0, 0.0], [0.0, 0.0]]
        c = world.client
        with _lock_context(lock):
            vis = pb.createVisualShape(pb.GEOM_MESH, vertices=verts, indices=[0, 2, 1, 0, 3, 2],
                                       uvs=uvs, normals=[[0, 0, -1]] * 4, physicsClientId=c)
            self.body = int(pb.createMultiBody(0, -1, vis, physicsClientId=c))
            tex = pb.loadTexture(str(tex_path), physicsClientId=c)
            pb.changeVisualShape(self.body, -1, textureUniqueId=tex, rgbaColor=[1, 1, 1, 1],
                                 physicsClientId=c)
        self.T_base_board = np.eye(4)
        self.set_pose(T_base_board)

    def set_pose(self, T_base_board: npt.ArrayLike) -> None:
        T = np.asarray(T_base_board, dtype=np.float64).copy()
        self.T_base_board = T
        quat = _quat_from_matrix(T[:3, :3])
        pos = T[:3, 3]
        with _lock_context(self.lock):
            pb.resetBasePositionAndOrientation(self.body, pos.tolist(), quat,
                                               physicsClientId=self.world.client)

    def hide(self) -> None:
        """Move the board far out of view."""
        T = np.eye(4)
        T[:3, 3] = [0.0, 0.0, -50.0]
        self.set_pose(T)

    def remove(self) -> None:
        with _lock_context(self.lock):
            pb.removeBody(self.body, physicsClientId=self.world.client)
        self._tmp.cleanup()


class SimToolMarker:
    """The tool marker (:class:`calibration.marker.ToolMarker`) glued on the arm's tool: a
    printed square (the marker in its white quiet zone) on a thin grey backing plate, moved to
    the *true* tool link's pose (:meth:`policies.world.SimWorld.tool_transform`, the body as
    built, which a worn arm's forward kinematics does not know) before every render of a
    :class:`VirtualCamera` it is attached to. Visual only: no collision shape, no mass, so the
    physics never feels it, while the arm's own links hide it from the camera as they would a
    real one.
    """

    def __init__(self, world: SimWorld, marker: ToolMarker,
                 lock: threading.Lock | threading.RLock | None = None,
                 px_per_cell: int = 32, backing: float = 0.002, grid: int = 16) -> None:
        self.world = world
        self.marker = marker
        self.lock = lock
        img, h = marker.image(px_per_cell=px_per_cell)
        half = h
        self._tmp = tempfile.TemporaryDirectory(prefix="fkdrl-marker-")
        tex_path = Path(self._tmp.name) / "marker.png"
        cv2.imwrite(str(tex_path), cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
        # The printed face is the marker frame's z = 0 plane, seen from +z; image row 0 is
        # the marker's +y edge, and PyBullet's texture v runs from the image's bottom row.
        # A grid of small triangles, not two: the tiny renderer interpolates texture
        # coordinates linearly in the image, which on two large triangles seen obliquely
        # shifts the printed edges inside the square by tenths of a pixel.
        k = grid
        u = np.linspace(0.0, 1.0, k + 1)
        uu, vv = np.meshgrid(u, u)
        uvs = np.stack([uu.ravel(), vv.ravel()], axis=1)
        verts = np.concatenate([(uvs * 2.0 - 1.0) * half, np.zeros((len(uvs), 1))], axis=1)
        idx = []
        for r in range(k):
            for col in range(k):
                a = r * (k + 1) + col
                idx += [a, a + 1, a + k + 2, a, a + k + 2, a + k + 1]
        c = world.client
        with _lock_context(lock):
            face = pb.createVisualShape(pb.GEOM_MESH, vertices=verts.tolist(), indices=idx,
                                        uvs=uvs.tolist(), normals=[[0, 0, 1]] * len(uvs),
                                        physicsClientId=c)
            self.body = int(pb.createMultiBody(0, -1, face, physicsClientId=c))
            tex = pb.loadTexture(str(tex_path), physicsClientId=c)
            pb.changeVisualShape(self.body, -1, textureUniqueId=tex, rgbaColor=[1, 1, 1, 1],
                                 physicsClientId=c)
            # Behind the print, so that from behind the camera sees a grey plate, not a
            # mirror image of the code.
            plate = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[h, h, backing / 2.0],
                                         visualFramePosition=[0, 0, -backing / 2.0 - 1e-4],
                                         rgbaColor=[0.45, 0.45, 0.45, 1], physicsClientId=c)
            self.backing = int(pb.createMultiBody(0, -1, plate, physicsClientId=c))
        self.follow()

    def T_base_marker(self) -> FloatArray:
        """The marker's true pose in the base frame (``(4, 4)``; read under the world lock)."""
        return self.world.tool_transform() @ self.marker.T_tool_marker

    def follow(self) -> None:
        """Move the marker to the tool link as it is now (the caller holds the world lock)."""
        # In the world frame, where the tool link is (the robot stands at the world origin).
        T = self.T_base_marker()
        quat = _quat_from_matrix(T[:3, :3])
        pos = T[:3, 3].tolist()
        for body in (self.body, self.backing):
            pb.resetBasePositionAndOrientation(body, pos, quat,
                                               physicsClientId=self.world.client)

    def remove(self) -> None:
        with _lock_context(self.lock):
            pb.removeBody(self.body, physicsClientId=self.world.client)
            pb.removeBody(self.backing, physicsClientId=self.world.client)
        self._tmp.cleanup()


def _quat_from_matrix(R: FloatArray) -> list[float]:
    """``(x, y, z, w)`` quaternion of a rotation matrix (PyBullet's order)."""
    rvec, _ = cv2.Rodrigues(np.asarray(R, dtype=np.float64))
    angle = float(np.linalg.norm(rvec))
    if angle < 1e-12:
        return [0.0, 0.0, 0.0, 1.0]
    axis = rvec.ravel() / angle
    s = np.sin(angle / 2.0)
    return [float(axis[0] * s), float(axis[1] * s), float(axis[2] * s), float(np.cos(angle / 2))]


def table_board_pose(x: float, y: float, yaw: float = 0.0,
                     z: float = PAPER_THICKNESS) -> FloatArray:
    """``T_base_board`` of a board lying face up at height ``z`` (m, base frame; by default on
    a table top at ``z = 0``, raised by the paper's thickness) with its origin at ``(x, y)`` and
    its ``x`` axis turned ``yaw`` (rad) from the base ``x`` axis.

    Face up means the board's ``z`` axis points down into the table.
    """
    return face_up_board_pose(x, y, yaw, z)


# --------------------------------------------------------------------------------------------
# Defaults for the mock world
# --------------------------------------------------------------------------------------------


def default_intrinsics(width: int = 640, height: int = 480,
                       hfov_deg: float = 60.0) -> CameraIntrinsics:
    """A webcam-like camera: 640 x 480, 60 degree horizontal field of view."""
    return CameraIntrinsics.from_fov(width, height, hfov_deg)


def default_camera_pose(model: RobotModel) -> FloatArray:
    """``T_base_cam`` for a fixed camera looking obliquely (about 50 degrees down) at the
    robot's workspace from in front of it and to the side, far enough that the workspace
    fills roughly the middle of a 60-degree image.

    The camera sits on the ``-y`` side so that the arm at its home pose, which reaches out
    along ``+x``, occludes as little of the table as it can.
    """
    ws = model.workspace
    cx, cy = sum(ws.x) / 2.0, sum(ws.y) / 2.0
    span = max(ws.x[1] - ws.x[0], ws.y[1] - ws.y[0], 0.1)
    dist = 2.2 * span + 0.15
    elev = np.radians(50.0)
    azim = np.radians(-60.0)  # from the workspace centre, direction towards the camera
    target = np.array([cx, cy, model.table_height])
    eye = target + dist * np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim),
                                    np.sin(elev)])
    return look_at(eye, target)


def random_board_poses(cam: CameraIntrinsics, T_base_cam: npt.ArrayLike, board: BoardSpec,
                       count: int, rng: np.random.Generator, *,
                       distance: tuple[float, float] = (0.3, 0.6), max_tilt_deg: float = 45.0,
                       margin_px: float = 15.0, min_height: float = 0.02) -> list[FloatArray]:
    """``T_base_board`` poses of a board held in front of the camera, as a person moving it for
    an intrinsics calibration would: anywhere in the image, tilted up to ``max_tilt_deg`` about
    the camera's ``x`` and ``y`` axes, at ``distance`` (m), printed face towards the camera,
    every corner at least ``margin_px`` inside the (undistorted) image, and the whole board at
    least ``min_height`` (m) above the base frame's ``z = 0`` (the table)."""
    from calibration.camera import transform_from_rt

    T_bc = np.asarray(T_base_cam, dtype=np.float64)
    x0, y0, x1, y1 = board.extent()
    centre = np.array([(x0 + x1) / 2.0, (y0 + y1) / 2.0, 0.0])
    corners = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], dtype=np.float64)
    Kinv = np.linalg.inv(cam.K)
    out: list[FloatArray] = []
    tilt = np.radians(max_tilt_deg)
    while len(out) < count:
        px = rng.uniform([0.15 * cam.width, 0.15 * cam.height],
                         [0.85 * cam.width, 0.85 * cam.height])
        d = rng.uniform(*distance)
        p_cam = d * (Kinv @ np.array([px[0], px[1], 1.0]))
        rx, ry = rng.uniform(-tilt, tilt, size=2)
        rz = rng.uniform(-0.5, 0.5)
        R = (cv2.Rodrigues(np.array([rx, 0.0, 0.0]))[0] @ cv2.Rodrigues(np.array([0.0, ry, 0.0]))[0]
             @ cv2.Rodrigues(np.array([0.0, 0.0, rz]))[0])
        T_cam_board = transform_from_rt(cv2.Rodrigues(R)[0], p_cam - R @ centre)
        pc = corners @ T_cam_board[:3, :3].T + T_cam_board[:3, 3]
        uv = pc[:, :2] / pc[:, 2:3] * [cam.fx, cam.fy] + [cam.cx, cam.cy]
        if (uv.min(axis=0) < margin_px).any() or (uv[:, 0].max() > cam.width - margin_px) or \
                (uv[:, 1].max() > cam.height - margin_px):
            continue
        T_base_board = T_bc @ T_cam_board
        if (corners @ T_base_board[:3, :3].T + T_base_board[:3, 3])[:, 2].min() < min_height:
            continue
        out.append(T_base_board)
    return out


def tool_board_mount() -> FloatArray:
    """``T_ee_board`` of the mock world's board carried by the arm
    (:func:`calibration.boards.default_tool_board`, 12 x 12 cm): glued flat on the side of the
    tool, its printed face along the tool's ``+z`` axis 15 mm out, spanning the tool's ``x``
    from 6 cm behind the tip to 6 cm beyond it."""
    from calibration.camera import transform_from_rt

    return transform_from_rt([np.pi, 0.0, 0.0], [-0.06, -0.06, 0.015])


def carried_board_poses(model: RobotModel, cam: CameraIntrinsics, T_base_cam: npt.ArrayLike,
                        board: BoardSpec, T_ee_board: npt.ArrayLike, rng: np.random.Generator,
                        *, joint_fraction: float = 0.6, min_facing: float = 0.5,
                        margin_px: float = 10.0, min_height: float = 0.01,
                        max_tries: int = 20000) -> Iterator[FloatArray]:
    """Joint angles ``q`` (rad, robot-file order) at which a board mounted on the tool at
    ``T_ee_board`` faces the camera, as a person moving the limp arm for a hand-eye
    calibration would choose them.

    Candidates are drawn uniformly within ``joint_fraction`` of each joint's limits; one is
    kept when the board's printed face turns towards the camera (cosine of the angle between
    its normal and the line of sight at least ``min_facing``), all four outer corners project
    ``margin_px`` inside the undistorted image, and the board stays ``min_height`` (m) above
    the table. Only geometry is checked: the arm may still hide part of the board, so render
    and detect before using a pose. Stops after ``max_tries`` candidates.
    """
    from calibration.camera import project_points
    from policies.kinematics import fk

    T_bc = np.asarray(T_base_cam, dtype=np.float64)
    T_eb = np.asarray(T_ee_board, dtype=np.float64)
    x0, y0, x1, y1 = board.extent()
    corners = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], dtype=np.float64)
    centre = corners.mean(axis=0)
    pinhole = cam.without_distortion()
    lo, hi = model.lower * joint_fraction, model.upper * joint_fraction
    for _ in range(max_tries):
        q = rng.uniform(lo, hi)
        T_bb = fk(model, q) @ T_eb
        pts = corners @ T_bb[:3, :3].T + T_bb[:3, 3]
        if pts[:, 2].min() < model.table_height + min_height:
            continue
        to_board = T_bb[:3, :3] @ centre + T_bb[:3, 3] - T_bc[:3, 3]
        if T_bb[:3, 2] @ to_board / np.linalg.norm(to_board) < min_facing:
            continue  # seen edge-on or from behind
        uv = project_points(pinhole, T_bc, pts)
        if not (np.isfinite(uv).all() and (uv >= margin_px).all()
                and (uv[:, 0] <= cam.width - 1 - margin_px).all()
                and (uv[:, 1] <= cam.height - 1 - margin_px).all()):
            continue
        yield q


MOCK_DISTORTION = (-0.12, 0.05, 0.0008, -0.0005, 0.0)
"""Lens distortion of the mock world's camera (a mild barrel, like a webcam's)."""


def default_virtual_camera(world: SimWorld, lock: threading.Lock | threading.RLock | None = None,
                           distortion: npt.ArrayLike | None = MOCK_DISTORTION,
                           marker: ToolMarker | str | None = "mock",
                           mirror: bool = False) -> VirtualCamera:
    """The mock world's fixed camera: :func:`default_intrinsics`, :func:`default_camera_pose`
    and :data:`MOCK_DISTORTION`. ``fkdrl calibrate wizard --mock`` calibrates this camera, and
    the shipped mock calibration (``calibration/shipped``) describes it.

    ``marker``: the tool marker it sees on the arm (``"mock"``: :func:`mock_tool_marker`;
    ``None``: none), rendered as a :class:`SimToolMarker` (one per world: a second camera on
    the same world sees the first one's marker). ``mirror``: render in a child process from a
    copy of the world (:meth:`VirtualCamera.render_elsewhere`), for a world a mock robot steps
    in another thread (the demo's); boards are not copied. Call :meth:`VirtualCamera.close`
    when done (the process is a daemon, and ends with this one anyway)."""
    cam = VirtualCamera(world, default_intrinsics(), default_camera_pose(world.model),
                        distortion=distortion, lock=lock)
    spec = None if marker is None else \
        mock_tool_marker(world.model) if isinstance(marker, str) else marker
    if mirror:
        cam.render_elsewhere([] if spec is None else [spec])
    elif spec is not None:
        cam.attached.append(tool_marker_in(world, spec, lock))
    return cam


_MARKERS: weakref.WeakKeyDictionary[SimWorld, SimToolMarker] = weakref.WeakKeyDictionary()


def tool_marker_in(world: SimWorld, marker: ToolMarker,
                   lock: threading.Lock | threading.RLock | None = None) -> SimToolMarker:
    """The world's tool marker: one glued on the tool per world (a second camera on the same
    world sees the same marker; another ``marker`` replaces it)."""
    old = _MARKERS.get(world)
    if old is not None and old.marker == marker and old.world.client == world.client:
        return old
    if old is not None:
        old.remove()
    _MARKERS[world] = new = SimToolMarker(world, marker, lock)
    return new


def mock_marker_mount(model: RobotModel) -> FloatArray:
    """``T_tool_marker`` of the marker on the mock arm's tool, per the robot's tool geometry.

    A tool along its ``x`` axis (arm4: the last link reaches out along ``x`` to the tip): the
    marker lies flat on the link's ``+y`` side, the side the mock world's camera sees in reach
    poses, its centre 35 mm behind the tip and 1.5 mm above the link's surface, its ``x``
    along the tool's. A tool along its ``z`` axis (arm7, pointing down at the table): a flag
    sticking out 25 mm past the link's side along the tool's ``+y``, 30 mm above the tip,
    facing up the tool axis (``-z``), where a camera looking down on the table sees it (the
    SO-101 too, whose tool row has neither length).
    """
    from calibration.camera import transform_from_rt

    r = model.geometry.link_radius
    # A tool row with neither length (the SO-101's, whose chain ends in the jaw's frame with
    # the jaws along z) is a tool along z: its -z faces a camera above the table at reach
    # poses, its +y only half of them.
    if abs(model.tool.a) > abs(model.tool.d):
        # columns: marker x = tool x, marker y = -tool z, marker z = tool y
        R = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = [-0.04, r + 0.0015, 0.0]
        return T
    return transform_from_rt([np.pi, 0.0, 0.0], [0.0, r + 0.03, -0.03])


def mock_tool_marker(model: RobotModel) -> ToolMarker:
    """The marker the mock arm carries: the default marker
    (:class:`calibration.marker.ToolMarker`: ``4X4_50`` id 42, 30 mm) at
    :func:`mock_marker_mount`. The wizard's ``marker`` step measures this mount."""
    return ToolMarker().with_mount(mock_marker_mount(model))


def marker_facing_poses(model: RobotModel, cam: CameraIntrinsics, T_base_cam: npt.ArrayLike,
                        marker: ToolMarker, rng: np.random.Generator, *,
                        joint_fraction: float = 0.6, min_facing: float = 0.6,
                        margin_px: float = 20.0, min_height: float = 0.02,
                        max_tries: int = 20000) -> Iterator[FloatArray]:
    """Joint angles ``q`` (rad) at which the tool ``marker`` (at its ``T_tool_marker``) faces
    the camera, as a person showing it for the wizard's marker step would choose them: drawn
    like :func:`carried_board_poses`, kept when the cosine between the marker's normal and the
    line of sight is at least ``min_facing``, its corners project ``margin_px`` inside the
    image and the tool stays ``min_height`` above the table. Geometry only: the arm may still
    hide the marker."""
    from calibration.camera import project_points
    from policies.kinematics import fk

    T_bc = np.asarray(T_base_cam, dtype=np.float64)
    corners = marker.corner_points()
    pinhole = cam.without_distortion()
    lo, hi = model.lower * joint_fraction, model.upper * joint_fraction
    for _ in range(max_tries):
        q = rng.uniform(lo, hi)
        T_bt = fk(model, q)
        T_bm = T_bt @ marker.T_tool_marker
        if min(T_bt[2, 3], T_bm[2, 3]) < model.table_height + min_height:
            continue
        to_cam = T_bc[:3, 3] - T_bm[:3, 3]
        if T_bm[:3, 2] @ to_cam / np.linalg.norm(to_cam) < min_facing:
            continue
        uv = project_points(pinhole, T_bc, corners @ T_bm[:3, :3].T + T_bm[:3, 3])
        if not (np.isfinite(uv).all() and (uv >= margin_px).all()
                and (uv[:, 0] <= cam.width - 1 - margin_px).all()
                and (uv[:, 1] <= cam.height - 1 - margin_px).all()):
            continue
        yield q


def virtual_camera_feed(vcam: VirtualCamera, mock: Any, *, max_age: float,
                        name: str = "virtual camera") -> ThreadedCamera | LockstepCamera:
    """The runner's camera over ``vcam`` in the world of ``mock`` (a
    :class:`hil.mock.MockRobot`), on the mock's clock: a triggered :class:`ThreadedCamera`
    (wall time, the render on a thread of its own) for a mock in real time; a
    :class:`LockstepCamera` for a lock-stepped one, whose frames are rendered and stamped on
    the simulated clock (``mock.clock``, waited for with ``mock.sleep``), so that what a run
    records does not depend on how long the CPU renderer takes. Not started; ``stop`` closes
    ``vcam``."""
    source = CallableSource(vcam.render, vcam.close)
    if getattr(mock, "realtime", True):
        return ThreadedCamera(source, max_age=max_age, triggered=True, name=name)
    return LockstepCamera(source, mock.clock, mock.sleep, latency=MOCK_FRAME_DELAY_S,
                          max_age=max_age, triggered=True, name=name)


MOCK_FRAME_DELAY_S = 0.5
"""Simulated seconds from asking the lock-stepped mock's camera for a frame to having it:
about what the mock's CPU renderer takes in real time (0.7-1.3 s a frame measured at load
average 4.5, less on an idle machine), so that a lock-step run holds the arm, ticking, about
as long before it sees the tool as a real-time run on the same mock does. One frame period
(33 ms) and 0.1 s left the worn arm less time to creep at each observation, and a round of
``tests/runner/test_finetune.py`` then recorded too few settled steps for its arrival model;
1 s left its parent recording too few steps."""
