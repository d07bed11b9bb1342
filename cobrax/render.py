"""Render a run directory (``cobrax simulate ... --out DIR``) to a GIF or MP4 with MuJoCo's
offscreen OpenGL renderer.

The MJX model has no ground geometry, so rendering builds its own ``MjModel`` from the robot
config (:func:`cobrax.robot.to_mjcf`) plus the terrain: a plane for flat/inclined rigid and
compliant ground, a static height field for a height-map surface, and for SCM a height field
over the SCM node grid whose elevation follows the soil: at each frame the latest terrain
snapshot taken at or before that time (``snap_level``, one per rollout segment; the undeformed
level before the first), or the final level when the run holds no snapshots. Each frame sets
``qpos`` from the log (free base = link 0's body origin and orientation, then the joint angles)
and a camera follows the smoothed centroid of the links, by default from behind and to the left
of the mean direction of travel, so that the body and its tracks are both in view.

Offscreen GL: ``MUJOCO_GL`` selects the backend (``egl``, ``osmesa`` or ``glfw``); when it is
unset, ``egl`` is used on Linux. The context is created through the backend's own module, so it
does not matter whether ``mujoco`` was imported before the variable was set. A context that
cannot be created raises :class:`GLUnavailable`.
"""

from __future__ import annotations

import os
import platform
import shutil
import subprocess

import numpy as np

if platform.system() == "Linux":
    os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402

from cobrax import io  # noqa: E402

REQUIRED = ("config.json", "rollout.npz")
LINK_RGBA = (np.array([0.85, 0.35, 0.15, 1.0]), np.array([0.95, 0.75, 0.2, 1.0]))
HEAD_RGBA = np.array([0.15, 0.35, 0.8, 1.0])


class GLUnavailable(RuntimeError):
    """Offscreen OpenGL could not be started (no EGL/OSMesa/display)."""


class RenderError(ValueError):
    """Bad input to the renderer: missing run files, unknown output format, bad options."""


# ------------------------------------------------------------------------------ GL context
def _backend() -> str:
    return os.environ.get("MUJOCO_GL", "").lower().strip() or (
        "egl" if platform.system() == "Linux" else "glfw"
    )


def _gl_context(width: int, height: int):
    backend = _backend()
    hint = (
        "offscreen GL is unavailable: could not create a MuJoCo OpenGL context with "
        f"MUJOCO_GL={backend!r}"
    )
    try:
        if backend == "egl":
            from mujoco.egl import GLContext
        elif backend == "osmesa":
            from mujoco.osmesa import GLContext
        elif backend in ("glfw", "glx", "enable", "enabled", "on", "true", "1", "cgl", "wgl"):
            from mujoco.glfw import GLContext
        else:
            raise GLUnavailable(
                f"offscreen GL is unavailable: MUJOCO_GL={backend!r} disables or does not name "
                "an OpenGL backend; try MUJOCO_GL=egl (GPU or Mesa EGL) or MUJOCO_GL=osmesa "
                "(software, needs libOSMesa)"
            )
        ctx = GLContext(width, height)
        ctx.make_current()
    except GLUnavailable:
        raise
    except Exception as e:  # ImportError, OSError, EGL/GLFW errors: all mean "no GL here"
        raise GLUnavailable(
            f"{hint} ({type(e).__name__}: {e}). Try MUJOCO_GL=egl (needs libEGL and a GPU or "
            "Mesa's EGL), MUJOCO_GL=osmesa (needs libOSMesa) or MUJOCO_GL=glfw with a display."
        ) from e
    return ctx


def gl_available(width: int = 16, height: int = 16) -> tuple[bool, str]:
    """(True, backend) if an offscreen context can be created and rendered into; else
    (False, the reason)."""
    try:
        model = mujoco.MjModel.from_xml_string(
            "<mujoco><worldbody><geom type='sphere' size='.1'/></worldbody></mujoco>"
        )
        r = _Offscreen(model, width, height)
        r.close()
    except GLUnavailable as e:
        return False, str(e)
    return True, _backend()


class _Offscreen:
    """Minimal offscreen renderer on our own GL context (see module docstring)."""

    def __init__(self, model, width: int, height: int):
        self.model = model
        self.width, self.height = width, height
        self.gl = _gl_context(width, height)
        try:
            self.con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.con)
        except Exception as e:
            self.gl.free()
            raise GLUnavailable(
                f"offscreen GL is unavailable: a GL context (MUJOCO_GL={_backend()!r}) was "
                f"created but MuJoCo could not set up rendering in it ({e}); try another "
                "backend: MUJOCO_GL=egl or MUJOCO_GL=osmesa"
            ) from e
        self.scene = mujoco.MjvScene(model, maxgeom=2000)
        self.opt = mujoco.MjvOption()
        self.cam = mujoco.MjvCamera()
        self.cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.rect = mujoco.MjrRect(0, 0, width, height)
        self._rgb = np.empty((height, width, 3), np.uint8)

    def upload_hfield(self, hid: int) -> None:
        mujoco.mjr_uploadHField(self.model, self.con, hid)

    def render(self, data) -> np.ndarray:
        mujoco.mjv_updateScene(
            self.model, data, self.opt, None, self.cam, mujoco.mjtCatBit.mjCAT_ALL, self.scene
        )
        mujoco.mjr_render(self.rect, self.scene, self.con)
        mujoco.mjr_readPixels(self._rgb, None, self.rect, self.con)
        return np.flipud(self._rgb).copy()

    def close(self) -> None:
        if self.con is not None:
            self.con.free()
            self.con = None
        if self.gl is not None:
            self.gl.free()
            self.gl = None


# ------------------------------------------------------------------------------ scene
class Terrain:
    """Ground geometry for the render model: ``kind`` "plane" (normal, z0) or "hfield"
    (grid ``levels`` (n, ny, nx) at times ``times`` (n,), node (0, 0) at ``origin``)."""

    def __init__(self, kind, normal=(0, 0, 1), z0=0.0, levels=None, times=None, origin=None,
                 spacing=None):  # fmt: skip
        self.kind = kind
        self.normal, self.z0 = np.asarray(normal, float), float(z0)
        self.levels = None if levels is None else np.asarray(levels, np.float64)
        self.times = None if times is None else np.asarray(times, float)
        self.origin, self.spacing = origin, spacing
        if kind == "hfield":
            lo, hi = float(self.levels.min()), float(self.levels.max())
            self.zmin, self.zrange = lo, max(hi - lo, 1e-4)

    def level_index(self, t: float) -> int:
        """The latest level at or before ``t`` (index 0 before the first time)."""
        return max(int(np.searchsorted(self.times, t + 1e-9, side="right")) - 1, 0)

    def normalised(self, i: int) -> np.ndarray:
        return ((self.levels[i] - self.zmin) / self.zrange).astype(np.float32).ravel()


def terrain_from_run(cfg, arrays: dict) -> Terrain:
    t = cfg.terrain
    if t.model == "scm":
        from cobrax.simulate import link_extent
        from cobrax.soil import make_scm

        rcfg = cfg.robot.to_robot_config(cfg.sim.dt, cfg.sim.gravity)
        model, _ = make_scm(t.scm, cfg.robot.n_links, extent=link_extent(rcfg))
        x0, _, y0, _ = model.extent()
        if "snap_level" in arrays:
            snap = np.asarray(arrays["snap_level"])
            level0 = snap[0] + np.asarray(arrays["snap_sinkage"])[0]
            levels = np.concatenate([level0[None], snap])
            times = np.concatenate([[0.0], np.asarray(arrays["snap_t"], float)])
        elif "final_level" in arrays:
            levels, times = np.asarray(arrays["final_level"])[None], np.zeros(1)
        else:
            raise RenderError("rollout.npz: SCM run without snap_level or final_level arrays")
        if levels.shape[1:] != (model.ny, model.nx):
            raise RenderError(
                f"rollout.npz: SCM level grid {levels.shape[1:]} does not match the config's "
                f"grid (ny, nx) = {(model.ny, model.nx)}"
            )
        return Terrain("hfield", levels=levels, times=times, origin=(x0, y0),
                       spacing=model.spacing)  # fmt: skip
    s = t.surface
    if s.kind == "heightmap":
        try:
            h = np.load(s.heightmap, allow_pickle=False)
        except OSError as e:
            raise RenderError(
                f"terrain.surface.heightmap: cannot read {s.heightmap!r}: {e}"
            ) from None
        return Terrain("hfield", levels=h[None], times=np.zeros(1), origin=tuple(s.origin),
                       spacing=s.spacing)  # fmt: skip
    a = np.deg2rad(s.incline_deg if s.kind == "incline" else 0.0)
    d = np.deg2rad(s.incline_dir_deg)
    normal = (np.sin(a) * np.cos(d), np.sin(a) * np.sin(d), np.cos(a))
    return Terrain("plane", normal=normal, z0=s.z0)


def _fmt(v) -> str:
    return " ".join(f"{x:.9g}" for x in np.atleast_1d(v))


def scene_mjcf(robot_mjcf: str, terrain: Terrain, width: int, height: int) -> str:
    """The robot MJCF plus visual settings, lights and the ground geometry."""
    assets = [
        '<texture type="skybox" builtin="gradient" rgb1=".75 .85 .95" rgb2=".95 .97 1" '
        'width="32" height="32"/>',
        '<texture name="ground" type="2d" builtin="checker" rgb1=".86 .77 .60" '
        'rgb2=".81 .72 .56" width="256" height="256"/>',
    ]
    ground = []
    if terrain.kind == "plane":
        assets.append(
            '<material name="ground" texture="ground" texrepeat="8 8" texuniform="true"/>'
        )
        ground.append(
            f'<geom name="ground" type="plane" size="0 0 0.05" pos="0 0 {terrain.z0:.9g}" '
            f'zaxis="{_fmt(terrain.normal)}" material="ground" contype="0" conaffinity="0"/>'
        )
    else:
        ny, nx = terrain.levels.shape[1:]
        d = terrain.spacing
        rx, ry = (nx - 1) * d / 2, (ny - 1) * d / 2
        cx, cy = terrain.origin[0] + rx, terrain.origin[1] + ry
        # one checker per 0.25 m over the whole field
        assets.append(
            f'<material name="ground" texture="ground" texrepeat="{_fmt([rx * 4, ry * 4])}"/>'
        )
        assets.append(
            f'<hfield name="terrain" nrow="{ny}" ncol="{nx}" '
            f'size="{_fmt([rx, ry, terrain.zrange, 0.05])}"/>'
        )
        ground.append(
            '<geom name="ground" type="hfield" hfield="terrain" '
            f'pos="{_fmt([cx, cy, terrain.zmin])}" material="ground" contype="0" conaffinity="0"/>'
        )
    ground.append(
        '<light name="sun" directional="true" pos="0 0 6" dir="-0.45 -0.35 -0.82" '
        'diffuse=".8 .8 .76" specular=".1 .1 .1" castshadow="true"/>'
    )
    head = (
        "<visual>"
        f'<global offwidth="{max(width, 640)}" offheight="{max(height, 480)}"/>'
        '<headlight ambient=".4 .4 .4" diffuse=".3 .3 .3" specular="0 0 0"/>'
        '<quality shadowsize="4096"/>'
        "</visual>"
        "<asset>" + "".join(assets) + "</asset>"
    )
    text = robot_mjcf.replace('<mujoco model="cobra">', '<mujoco model="cobra">' + head, 1)
    return text.replace("<worldbody>", "<worldbody>" + "".join(ground), 1)


# ------------------------------------------------------------------------------ run input
def load_run(run_dir: str):
    """(Config, rollout arrays) of a run directory; RenderError if it is incomplete."""
    from cobrax.config import load_config

    if not os.path.isdir(run_dir):
        raise RenderError(f"{run_dir}: run directory not found (make one with cobrax simulate)")
    missing = [f for f in REQUIRED if not os.path.isfile(os.path.join(run_dir, f))]
    if missing:
        raise RenderError(
            f"{run_dir}: not a complete run directory, missing {', '.join(missing)} "
            "(written by cobrax simulate CONFIG --out DIR)"
        )
    import json

    with open(os.path.join(run_dir, "config.json")) as f:
        raw = json.load(f)
    cfg = load_config(None, [], raw=raw)
    arrays = io.load_npz(os.path.join(run_dir, "rollout.npz"))
    need = ("t", "xpos", "xquat", "q")
    lacking = [k for k in need if k not in arrays]
    if lacking:
        raise RenderError(f"{run_dir}/rollout.npz: missing arrays {', '.join(lacking)}")
    return cfg, arrays


def _smooth(x: np.ndarray, t: np.ndarray, tau: float) -> np.ndarray:
    """Gaussian smoothing (std ``tau`` seconds) of x (T, k) sampled at t, edge-normalised."""
    if tau <= 0 or len(t) < 3:
        return x
    dt = max(float(np.median(np.diff(t))), 1e-9)
    h = int(np.ceil(3 * tau / dt))
    w = np.exp(-0.5 * (np.arange(-h, h + 1) * dt / tau) ** 2)
    num = np.stack([np.convolve(x[:, j], w, mode="same") for j in range(x.shape[1])], 1)
    den = np.convolve(np.ones(len(x)), w, mode="same")[:, None]
    return num / den


def _hold_finite(*arrays):
    """Replace time samples (axis 0) that are not finite in any array by the last finite one
    (a diverged run renders its last good pose instead of failing)."""
    ok = np.all([np.isfinite(a.reshape(len(a), -1)).all(axis=1) for a in arrays], axis=0)
    if ok.all():
        return arrays
    if not ok.any():
        raise RenderError("rollout.npz: no time sample with a finite robot pose")
    src = np.maximum.accumulate(np.where(ok, np.arange(len(ok)), -1))
    src = np.where(src < 0, int(np.argmax(ok)), src)
    return tuple(a[src] for a in arrays)


def frame_indices(t: np.ndarray, fps: float, start: float | None, end: float | None):
    """Log indices (nearest sample) of frames at start, start + 1/fps, ... <= end."""
    t0 = float(t[0]) if start is None else float(start)
    t1 = float(t[-1]) if end is None else float(end)
    if not t1 >= t0:
        raise RenderError(f"--start/--end: empty time range [{t0}, {t1}]")
    n = int(np.floor((t1 - t0) * fps + 1e-9)) + 1
    times = t0 + np.arange(n) / fps
    idx = np.clip(np.searchsorted(t, times), 1, len(t) - 1)
    idx = np.where(np.abs(t[idx - 1] - times) <= np.abs(t[idx] - times), idx - 1, idx)
    return idx, times


# ------------------------------------------------------------------------------ writers
def _write_gif(frames, path: str, fps: float, colors: int) -> None:
    from PIL import Image

    imgs = [Image.fromarray(f) for f in frames]
    # one palette for the whole clip (from a strip of sample frames): no flicker, smaller file
    sample = imgs[:: max(1, len(imgs) // 8)][:8]
    strip = Image.new("RGB", (imgs[0].width, imgs[0].height * len(sample)))
    for k, im in enumerate(sample):
        strip.paste(im, (0, k * imgs[0].height))
    pal = strip.quantize(colors=colors, method=Image.Quantize.MEDIANCUT)
    q = [im.quantize(palette=pal, dither=Image.Dither.NONE) for im in imgs]
    with io.atomic_path(path, ".gif") as tmp:
        q[0].save(
            tmp,
            format="GIF",
            save_all=True,
            append_images=q[1:],
            duration=max(int(round(1000 / fps)), 20),
            loop=0,
            optimize=True,
            disposal=1,
        )


def _mp4_writer(path: str):
    """(imageio.v3 module or None, ffmpeg path or None); RenderError when neither exists."""
    try:
        import imageio.v3 as iio
    except ImportError:
        iio = None
    ffmpeg = shutil.which("ffmpeg")
    if iio is None and ffmpeg is None:
        raise RenderError(
            f"{path}: writing .mp4 needs imageio (with imageio-ffmpeg or pyav) or an ffmpeg "
            "executable on PATH, and neither is available; write a .gif instead (--out FILE.gif)"
        )
    return iio, ffmpeg


def _write_mp4(frames, path: str, fps: float) -> None:
    iio, ffmpeg = _mp4_writer(path)
    h, w = frames[0].shape[:2]
    with io.atomic_path(path, ".mp4") as tmp:
        if iio is not None:
            try:
                iio.imwrite(tmp, np.stack(frames), fps=fps, extension=".mp4")
                return
            except Exception as e:  # imageio without an mp4 plugin (imageio-ffmpeg / pyav)
                if ffmpeg is None:
                    raise RenderError(
                        f"{path}: imageio could not write .mp4 ({type(e).__name__}: {e}); install "
                        "imageio-ffmpeg or pyav, or write a .gif instead (--out FILE.gif)"
                    ) from e
        cmd = [ffmpeg, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24",
               "-s", f"{w}x{h}", "-r", f"{fps:g}", "-i", "-", "-pix_fmt", "yuv420p",
               "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2", "-f", "mp4", tmp]  # fmt: skip
        p = subprocess.run(cmd, input=np.stack(frames).tobytes(), capture_output=True)
        if p.returncode != 0:
            raise RenderError(f"{path}: ffmpeg failed: {p.stderr.decode(errors='replace')[-400:]}")


# ------------------------------------------------------------------------------ main entry
def render_run(
    run_dir: str,
    out_path: str,
    fps: float = 15.0,
    width: int = 480,
    height: int = 320,
    start: float | None = None,
    end: float | None = None,
    distance: float = 2.4,
    elevation: float = -35.0,
    azimuth: float = 135.0,
    colors: int = 96,
) -> dict:
    """Render ``run_dir`` to ``out_path`` (.gif or .mp4) and return a small report dict
        (path, frames, fps, size, bytes, terrain). ``start``/``end`` in seconds of simulated time
        (default: the whole log). The camera follows the robot's smoothed centroid at ``distance``
    (m) and ``elevation`` (deg), its azimuth ``azimuth`` deg from the mean direction of travel
    (90: looking across it, travel to the right; 180: from behind).
        Raises RenderError for bad input, GLUnavailable when offscreen GL is missing."""
    ext = os.path.splitext(out_path)[1].lower()
    if ext not in (".gif", ".mp4"):
        raise RenderError(f"--out {out_path!r}: expected a .gif or .mp4 file name")
    if not (fps > 0 and width >= 16 and height >= 16):
        raise RenderError(f"fps must be > 0 and width, height >= 16 (got {fps}, {width}, {height})")
    if ext == ".mp4":
        _mp4_writer(out_path)  # fail before rendering, not after
    cfg, a = load_run(run_dir)
    from cobrax.robot import to_mjcf

    rcfg = cfg.robot.to_robot_config(cfg.sim.dt, cfg.sim.gravity)
    terrain = terrain_from_run(cfg, a)
    model = mujoco.MjModel.from_xml_string(scene_mjcf(to_mjcf(rcfg), terrain, width, height))
    t = np.asarray(a["t"], float)
    xpos, xquat, q = _hold_finite(*(np.asarray(a[k], float) for k in ("xpos", "xquat", "q")))
    if q.shape[1] != model.nq - 7 or xpos.shape[1] != rcfg.n_links:
        raise RenderError(
            f"{run_dir}/rollout.npz: {xpos.shape[1]} links / {q.shape[1]} joints do not match "
            f"the config's robot ({rcfg.n_links} links)"
        )
    for i in range(rcfg.n_links):
        g = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"g{i}")
        model.geom_rgba[g] = HEAD_RGBA if i == 0 else LINK_RGBA[i % 2]
    idx, times = frame_indices(t, fps, start, end)
    data = mujoco.MjData(model)
    hid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_HFIELD, "terrain")
    # camera: smoothed link centroid; azimuth across the mean direction of travel
    centre = _smooth(xpos.mean(axis=1), t, tau=0.5)
    dxy = centre[idx[-1], :2] - centre[idx[0], :2]
    heading = np.degrees(np.arctan2(dxy[1], dxy[0])) if np.hypot(*dxy) > 0.05 else 0.0
    r = _Offscreen(model, width, height)
    frames, shown = [], -1
    try:
        r.cam.azimuth = heading + azimuth
        r.cam.elevation = elevation
        r.cam.distance = distance
        for i, tf in zip(idx, times):
            if hid >= 0:
                k = terrain.level_index(tf)
                if k != shown:
                    n = model.hfield_nrow[hid] * model.hfield_ncol[hid]
                    adr = model.hfield_adr[hid]
                    model.hfield_data[adr : adr + n] = terrain.normalised(k)
                    r.upload_hfield(hid)
                    shown = k
            data.qpos[0:3] = xpos[i, 0]
            data.qpos[3:7] = xquat[i, 0]
            data.qpos[7:] = q[i]
            mujoco.mj_kinematics(model, data)
            r.cam.lookat[:] = centre[i]
            frames.append(r.render(data))
    finally:
        r.close()
    if ext == ".gif":
        _write_gif(frames, out_path, fps, colors)
    else:
        _write_mp4(frames, out_path, fps)
    return dict(
        path=out_path,
        frames=len(frames),
        fps=fps,
        size=[width, height],
        bytes=os.path.getsize(out_path),
        terrain=cfg.terrain.model,
        t_range=[float(times[0]), float(times[-1])],
    )
