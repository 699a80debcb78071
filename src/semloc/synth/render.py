"""Headless rendering with pyrender (EGL, OSMesa fallback): colour, exact labels, instances and depth.

Per frame two passes: a shaded, multisampled colour pass, and a segmentation pass (``RenderFlags.SEG``,
no multisampling) that encodes the Cityscapes labelId in red and a 16-bit instance id in green/blue.
The depth of the segmentation pass is sampled at pixel centres, so it is exact for back-projection.
Appearance effects that pyrender does not model (fog, exposure, gamma, sensor noise, motion blur)
are applied afterwards in :func:`postprocess`.

Camera conventions: semloc/COLMAP world→camera poses (x right, y down, z forward); pyrender's
``IntrinsicsCamera`` uses the OpenGL frame (y up, z backward) and principal points in the COLMAP
convention (pixel centres at +0.5), so COLMAP ``PINHOLE`` params are passed through unchanged.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from semloc.geometry import Camera, Pose
from semloc.semantics.cityscapes import label_by_name
from semloc.synth import textures as tx
from semloc.synth.config import ConditionConfig
from semloc.synth.geometry import SceneObject, merge_parts

logger = logging.getLogger(__name__)

#: point-light intensity of a street lamp by time of day (pyrender units: radiance · m²)
LAMP_INTENSITY = {"day": 0.0, "dusk": 12.0, "night": 22.0}

#: OpenCV (x right, y down, z forward) → OpenGL (x right, y up, z backward) camera axes
CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def _import_pyrender():
    """Import pyrender headless: EGL if available, else OSMesa (``PYOPENGL_PLATFORM`` wins if set)."""
    if "PYOPENGL_PLATFORM" not in os.environ:
        os.environ["PYOPENGL_PLATFORM"] = "egl"
    import pyrender

    return pyrender


def make_renderer(width: int, height: int):
    """An offscreen renderer; falls back from EGL to OSMesa with a clear error if neither works."""
    pyrender = _import_pyrender()
    try:
        return pyrender.OffscreenRenderer(width, height)
    except Exception as err:  # EGL device missing: the platform is fixed at import, so say what to do
        raise RuntimeError(
            f"cannot create an offscreen {os.environ.get('PYOPENGL_PLATFORM')} renderer ({err}); install "
            "libegl1 libegl-mesa0 libgl1-mesa-dri, or libosmesa6 and set PYOPENGL_PLATFORM=osmesa"
        ) from err


@dataclass
class Frame:
    rgb: np.ndarray  # H×W×3 float32 linear-ish [0, 1] before post-processing
    labels: np.ndarray  # H×W uint8 Cityscapes labelIds
    instances: np.ndarray  # H×W uint16 (0 = none)
    depth: np.ndarray  # H×W float32 metres along the optical axis (camera z); 0 = nothing


def sun_direction(cond: ConditionConfig) -> np.ndarray:
    el, az = np.radians(cond.sun_elevation), np.radians(cond.sun_azimuth)
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def look_rotation(z_axis: np.ndarray) -> np.ndarray:
    """A rotation (columns x, y, z) whose z column is ``z_axis``."""
    z = z_axis / np.linalg.norm(z_axis)
    helper = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], 1)


def lit_window_texture(win_ids: np.ndarray, share: float, seed: int, key: str) -> np.ndarray:
    """Emission map of a facade at night: a deterministic ``share`` of its windows glow warm."""
    n = int(win_ids.max()) + 1
    if n <= 0 or share <= 0:
        return np.zeros(win_ids.shape + (3,), np.uint8)
    rng = np.random.default_rng([seed, tx.stable_seed("lit", key)])
    lit = rng.random(n) < share
    tint = rng.uniform(0.6, 1.0, (n, 1)) * np.array([[1.0, 0.8, 0.5]])
    colour = np.where(lit[:, None], tint, 0.0)
    out = np.zeros(win_ids.shape + (3,), np.float32)
    inside = win_ids >= 0
    out[inside] = colour[win_ids[inside]]
    return tx.to_uint8(out)


def _deterministic_scene_class(pyrender: Any) -> type:
    """A ``pyrender.Scene`` whose node collections iterate in name order.

    pyrender keeps nodes in sets (ordered by memory address), so draw order and light order would change
    from run to run; with equal depths or floating-point sums that changes pixels. Sorting by the node
    names we assign makes rendering byte-reproducible.
    """

    class DeterministicScene(pyrender.Scene):
        #: mesh nodes skipped in the next render (objects outside the view frustum); GL data stays uploaded
        culled: frozenset = frozenset()

        @property
        def mesh_nodes(self) -> list:
            return sorted((n for n in self._mesh_nodes if n not in self.culled), key=lambda n: n.name)

        @property
        def light_nodes(self) -> list:
            nodes = self._point_light_nodes | self._spot_light_nodes | self._directional_light_nodes
            return sorted(nodes, key=lambda n: n.name)

    return DeterministicScene


class SceneRenderer:
    """Builds one pyrender scene per (condition, set of objects) and renders frames from it."""

    def __init__(self, width: int, height: int, znear: float = 0.1, zfar: float = 900.0):
        self.pyrender = _import_pyrender()
        self.width, self.height = width, height
        self.znear, self.zfar = znear, zfar
        self.renderer = make_renderer(width, height)
        self.scene: Any | None = None  # a pyrender Scene (untyped package) once built
        self.seg_map: dict = {}
        self.light_nodes: list = []
        self.lamps = np.zeros((0, 3))
        self.cond: ConditionConfig | None = None
        self._textures: dict[tuple[str, str], object] = {}

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.delete()
            self.renderer = None

    # -- scene --------------------------------------------------------------------------------

    def _texture(self, bank: tx.TextureBank, key: str, season: str):
        if (key, season) not in self._textures:
            img = np.ascontiguousarray(bank.get(key, season))
            if (img.shape[1] * 3) % 4:
                # OpenGL reads texture rows 4-byte aligned: resample to a width that is a multiple of 4
                # (else rows are skewed and the last ones read past the buffer: garbage, non-reproducible)
                import cv2

                img = cv2.resize(img, ((img.shape[1] + 3) // 4 * 4, img.shape[0]), interpolation=cv2.INTER_LINEAR)
            self._textures[(key, season)] = self.pyrender.Texture(source=img, source_channels="RGB")
        return self._textures[(key, season)]

    def _emission(self, bank: tx.TextureBank, key: str, cond: ConditionConfig, cond_name: str, seed: int):
        """(texture, factor) of an emissive key under a condition, or (None, 0)."""
        dark = cond.time != "day"
        if key == "sky":
            k = f"sky@{cond_name}"
            if k not in bank:
                rng = np.random.default_rng([seed, tx.stable_seed("sky", cond_name)])
                bank.add(k, tx.sky(rng, cond.sky_top, cond.sky_horizon, cond.clouds, cond.time == "night"))
            return self._texture(bank, k, "any"), 1.0
        if key.endswith("#win"):
            if cond.lit_windows <= 0:
                return None, 0.0
            k = f"{key}@{cond_name}"
            if k not in bank:
                bank.add(k, lit_window_texture(bank.get(key), cond.lit_windows, seed, key))
            return self._texture(bank, k, "any"), 0.9
        if key == "lamp_head#emit":
            return (self._texture(bank, key, "any"), 1.0) if cond.street_lights else (None, 0.0)
        if key == "traffic_light#emit":
            return self._texture(bank, key, "any"), (1.0 if dark else 0.7)
        if key.endswith("#emit"):  # vehicle lamps
            return (self._texture(bank, key, "any"), 0.9) if dark else (None, 0.0)
        raise KeyError(f"unknown emissive texture {key!r}")

    def _mesh(self, obj: SceneObject, bank: tx.TextureBank, cond: ConditionConfig, cond_name: str, seed: int):
        pr = self.pyrender
        prims = []
        for part in obj.parts:
            if part.seasons and cond.season not in part.seasons:
                continue
            emissive_tex, factor = (None, 0.0)
            if part.emissive:
                emissive_tex, factor = self._emission(bank, part.emissive, cond, cond_name, seed)
            if part.texture == "sky":  # pure emission: unaffected by sun and ambient
                base_tex, base_colour = None, [0.0, 0.0, 0.0, 1.0]
            else:
                base_tex, base_colour = self._texture(bank, part.texture, cond.season), [1.0, 1.0, 1.0, 1.0]
            strength = float(np.sqrt(factor))  # pyrender applies the emissive factor twice
            mat = pr.MetallicRoughnessMaterial(
                baseColorFactor=base_colour,
                baseColorTexture=base_tex,
                metallicFactor=0.0,
                roughnessFactor=0.9,
                emissiveTexture=emissive_tex,
                emissiveFactor=[strength] * 3 if emissive_tex is not None else None,
            )
            prims.append(
                pr.Primitive(
                    positions=part.positions,
                    normals=part.normals,
                    texcoord_0=part.uvs,
                    indices=part.faces,
                    material=mat,
                )
            )
        return pr.Mesh(primitives=prims) if prims else None

    def build(
        self,
        objects: list[SceneObject],
        bank: tx.TextureBank,
        cond: ConditionConfig,
        cond_name: str,
        seed: int,
        lamps: list[np.ndarray],
    ) -> None:
        """A new scene with ``objects`` under condition ``cond``.

        Objects without a ``model`` (the static city) are merged per class into one node each (few draw
        calls; instance id 0); objects with a model (vehicles, people) keep one node and instance id each
        and share their model's mesh. Textures stay uploaded between scenes (pyrender keeps what the new
        scene still uses).
        """
        pr = self.pyrender
        scene = _deterministic_scene_class(pr)(
            bg_color=[0.0, 0.0, 0.0, 1.0], ambient_light=np.asarray(cond.ambient, np.float64)
        )
        self.seg_map = {}
        static: dict[str, list] = {}
        for obj in objects:
            if not obj.model:
                static.setdefault(obj.label, []).extend(obj.parts)
        for label in sorted(static):
            merged = SceneObject(label, merge_parts(static[label]))
            mesh = self._mesh(merged, bank, cond, cond_name, seed)
            if mesh is not None:
                self.seg_map[scene.add(mesh, name=f"static_{label}")] = (label_by_name(label).id, 0, 0)
        meshes: dict[str, object] = {}
        self.bounds = []  # (node, centre, radius) of every object node, for frustum culling
        for obj in objects:
            if not obj.model:
                continue
            if obj.model not in meshes:
                meshes[obj.model] = self._mesh(obj, bank, cond, cond_name, seed)
            if meshes[obj.model] is None:
                continue
            if not 0 < obj.instance <= 0xFFFF:
                raise ValueError(f"instance id {obj.instance} of {obj.kind} must be in 1..65535")
            node = scene.add(meshes[obj.model], pose=obj.pose, name=f"object_{obj.instance:05d}")
            pts = np.concatenate([p.positions for p in obj.parts]) @ obj.pose[:3, :3].T + obj.pose[:3, 3]
            centre = (pts.min(0) + pts.max(0)) / 2
            self.bounds.append((node, centre, float(np.linalg.norm(pts.max(0) - pts.min(0)) / 2)))
            self.seg_map[node] = (label_by_name(obj.label).id, obj.instance >> 8, obj.instance & 0xFF)
        if cond.sun_intensity > 0:
            T = np.eye(4)
            T[:3, :3] = look_rotation(sun_direction(cond))  # the light shines along its -z axis
            scene.add(
                pr.DirectionalLight(color=np.asarray(cond.sun_color), intensity=cond.sun_intensity),
                pose=T,
                name="light_sun",
            )
        self.light_nodes = []
        self.lamps = np.asarray(lamps, np.float64).reshape(-1, 3)
        if cond.street_lights and len(self.lamps):
            import pyrender.renderer as prr

            k = min(cond.lights_per_frame, len(self.lamps))
            prr.MAX_N_LIGHTS = max(prr.MAX_N_LIGHTS, k)
            for i in range(k):
                light = pr.PointLight(color=np.array([1.0, 0.85, 0.6]), intensity=LAMP_INTENSITY[cond.time])
                self.light_nodes.append(scene.add(light, pose=np.eye(4), name=f"light_lamp{i:03d}"))
        self.cam_node = None
        self.scene, self.cond = scene, cond

    # -- frames -------------------------------------------------------------------------------

    def _place_lights(self, center: np.ndarray, forward: np.ndarray) -> None:
        if not self.light_nodes:
            return
        if self.scene is None:
            raise RuntimeError("SceneRenderer lights placed before build()")
        rel = self.lamps - center
        dist = np.linalg.norm(rel, axis=1)
        behind = (rel @ forward) < -8.0
        order = np.lexsort((np.arange(len(dist)), dist + 1000.0 * behind))  # nearest in front, ties by index
        for node, idx in zip(self.light_nodes, order):
            T = np.eye(4)
            T[:3, 3] = self.lamps[idx]
            self.scene.set_pose(node, T)

    def _cull(self, camera: Camera, pose: Pose) -> None:
        """Skip object nodes whose bounding sphere lies outside the view frustum (conservative)."""
        if not self.bounds:
            return
        centres = np.array([b[1] for b in self.bounds])
        radii = np.array([b[2] for b in self.bounds])
        Xc = pose.transform(centres)
        fx, fy, cx, cy = camera.params[:4]
        tx_ = max(cx, camera.width - cx) / fx  # tangent of the half field of view (widest side)
        ty_ = max(cy, camera.height - cy) / fy
        slack_x, slack_y = radii * np.sqrt(1 + tx_**2), radii * np.sqrt(1 + ty_**2)
        inside = (
            (Xc[:, 2] > -radii)
            & (Xc[:, 2] < self.zfar + radii)
            & (np.abs(Xc[:, 0]) < Xc[:, 2] * tx_ + slack_x)
            & (np.abs(Xc[:, 1]) < Xc[:, 2] * ty_ + slack_y)
        )
        if self.scene is None:
            raise RuntimeError("SceneRenderer culling before build()")
        self.scene.culled = frozenset(b[0] for b, keep in zip(self.bounds, inside) if not keep)

    def render(self, camera: Camera, pose: Pose) -> Frame:
        pr = self.pyrender
        if self.scene is None:
            raise RuntimeError("SceneRenderer.render() called before build()")
        fx, fy, cx, cy = camera.params[:4]
        cam = pr.IntrinsicsCamera(fx=fx, fy=fy, cx=cx, cy=cy, znear=self.znear, zfar=self.zfar)
        T_cv = pose.inverse().matrix()  # camera → world
        if self.cam_node is not None:
            self.scene.remove_node(self.cam_node)
        self.cam_node = self.scene.add(cam, pose=T_cv @ CV_TO_GL, name="camera")
        self._place_lights(pose.center, pose.R[2])
        self._cull(camera, pose)
        colour, _ = self.renderer.render(self.scene)
        seg, depth = self.renderer.render(self.scene, flags=pr.RenderFlags.SEG, seg_node_map=self.seg_map)
        labels = seg[..., 0].copy()
        instances = (seg[..., 1].astype(np.uint16) << 8) | seg[..., 2].astype(np.uint16)
        labels[labels == 0] = label_by_name("sky").id  # nothing rendered: looking into the sky
        return Frame(colour.astype(np.float32) / 255.0, labels, instances, depth.astype(np.float32))


def postprocess(frame: Frame, cond: ConditionConfig, rng: np.random.Generator) -> np.ndarray:
    """Fog, exposure, gamma, motion blur and sensor noise → sRGB uint8."""
    import cv2

    img = frame.rgb
    if cond.fog_distance > 0:
        d = np.where(frame.depth > 0, frame.depth, 1e4)
        f = np.exp(-d / cond.fog_distance)[..., None]
        img = img * f + (np.asarray(cond.fog_color, np.float32) / 255.0) * (1.0 - f)
    exposure = rng.uniform(cond.exposure[0], cond.exposure[1])
    gamma = rng.uniform(cond.gamma[0], cond.gamma[1])
    img = np.clip(img * exposure, 0.0, 1.0) ** (1.0 / gamma)
    if cond.blur > 0:
        length = rng.uniform(0.0, cond.blur)
        if length >= 1.0:
            angle = rng.uniform(0, np.pi)
            k = int(np.ceil(length)) * 2 + 1
            kernel = np.zeros((k, k), np.float32)
            c = k // 2
            dx, dy = np.cos(angle) * length / 2, np.sin(angle) * length / 2
            cv2.line(
                kernel,
                (int(round(c - dx * 4)), int(round(c - dy * 4))),
                (int(round(c + dx * 4)), int(round(c + dy * 4))),
                1.0,
                1,
                cv2.LINE_AA,
                shift=2,
            )
            kernel /= max(float(kernel.sum()), 1e-6)
            img = cv2.filter2D(img, -1, kernel, borderType=cv2.BORDER_REFLECT)
    if cond.noise > 0:
        sigma = cond.noise * np.sqrt(np.clip(img, 0.02, 1.0))  # signal-dependent (shot) + read noise
        img = img + rng.standard_normal(img.shape).astype(np.float32) * (sigma + cond.noise * 0.3)
    # mild vignetting, as in real lenses
    h, w = img.shape[:2]
    yy, xx = np.ogrid[0:h, 0:w]
    r2 = ((xx - w / 2) / (w / 2)) ** 2 + ((yy - h / 2) / (h / 2)) ** 2
    img = img * (1.0 - 0.12 * r2[..., None] / 2)
    return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
