"""OpenCV renderer of the six nuScenes cameras: ground texture, sky, shaded cuboids, instance ids.

* **Ground** (asphalt, lane paint, crossing stripes, sidewalks, grass) is drawn once per scene into a
  top-down texture of the town (``GroundTexture``) and projected into every camera with the exact
  ground-plane homography ``K [r1 r2 t]`` (``cv2.warpPerspective``), which is the correct pinhole
  perspective for the flat ground. Pixels whose ray does not reach the ground get the sky gradient;
  distance haze blends far ground into the horizon colour.
* **Objects** are convex prisms (cuboids, or frusta for cones) made of parts; each visible face is
  clipped against the view frustum (near plane and image borders, Sutherland-Hodgman) *before*
  projection, shaded from a per-scene light direction, and drawn far-to-near (painter's algorithm).
  The same polygons are drawn into an ``int32`` instance-id buffer.
* **Appearance** varies per scene (light, sky, haze, palette of the ground) and per frame (gain
  jitter, noise, slight blur), all from the scene's ``np.random.Generator``.

Images are produced in BGR (OpenCV's order) as ``uint8`` arrays of shape (H, W, 3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from uniad.conventions import CAMERAS, Camera, default_rig
from uniad.geometry import box_corners, invert, transform

NEAR_M = 0.1
#: Faces of a prism with corners ordered as ``uniad.geometry.box_corners``.
_FACES = (
    (4, 5, 6, 7),  # top
    (0, 1, 5, 4),  # front (+x)
    (1, 2, 6, 5),  # right (-y)
    (2, 3, 7, 6),  # back
    (3, 0, 4, 7),  # left
    (0, 3, 2, 1),  # bottom
)
_FACE_IDX = np.asarray(_FACES)


@dataclass
class Part:
    """A convex prism: ``corners`` (8, 3) in the frame of the render call, BGR ``colour``.

    ``face_colours`` optionally overrides the colour per face index of ``_FACES``; ``layer``
    orders parts of one object (higher is drawn later, e.g. a car's cabin on its body).
    """

    corners: np.ndarray
    colour: tuple[int, int, int]
    face_colours: dict[int, tuple[int, int, int]] = field(default_factory=dict)
    layer: int = 0


@dataclass
class RenderObject:
    """An object to draw: instance id (> 0) and its parts."""

    id: int
    parts: list[Part]


@dataclass
class Appearance:
    """Per-scene look: light, sky, haze and noise levels."""

    light_dir: np.ndarray  # (3,) unit vector towards the light, local/global frame
    ambient: float
    diffuse: float
    sky_top: tuple[float, float, float]  # BGR
    sky_horizon: tuple[float, float, float]
    haze_m: float
    gain: float
    noise_sigma: float
    blur_prob: float

    @classmethod
    def sample(cls, rng: np.random.Generator) -> Appearance:
        az = rng.uniform(-math.pi, math.pi)
        el = rng.uniform(math.radians(20), math.radians(70))
        light = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        overcast = rng.random() < 0.3
        if overcast:
            top = np.array([175, 170, 165]) + rng.normal(0, 8, 3)
            hor = np.array([205, 205, 200]) + rng.normal(0, 6, 3)
        else:
            top = np.array([205, 140, 80]) + rng.normal(0, 12, 3)
            hor = np.array([235, 215, 195]) + rng.normal(0, 8, 3)
        return cls(
            light_dir=light,
            ambient=float(rng.uniform(0.6, 0.75) if overcast else rng.uniform(0.4, 0.55)),
            diffuse=float(rng.uniform(0.15, 0.3) if overcast else rng.uniform(0.4, 0.6)),
            sky_top=tuple(float(v) for v in np.clip(top, 0, 255)),  # type: ignore[arg-type]
            sky_horizon=tuple(float(v) for v in np.clip(hor, 0, 255)),  # type: ignore[arg-type]
            haze_m=float(rng.uniform(120.0, 260.0)),
            gain=float(rng.uniform(0.8, 1.15)),
            noise_sigma=float(rng.uniform(1.0, 5.0)),
            blur_prob=float(rng.uniform(0.0, 0.5)),
        )


@dataclass
class GroundTexture:
    """A top-down BGR image of the ground: pixel (u, v) is local point (x0 + u*res, y0 + v*res)."""

    image: np.ndarray  # (Hn, Wn, 3) uint8
    x0: float
    y0: float
    res: float
    border: tuple[int, int, int]

    def tex2local(self) -> np.ndarray:
        """3x3 affine map of texture pixel coordinates to local (x, y)."""
        return np.array([[self.res, 0.0, self.x0], [0.0, self.res, self.y0], [0.0, 0.0, 1.0]])


class Renderer:
    """Renders the six cameras of ``rig`` at ``image_size_wh`` (W, H)."""

    def __init__(
        self, image_size_wh: tuple[int, int], rig: dict[str, Camera] | None = None
    ) -> None:
        w, h = image_size_wh
        if w < 16 or h < 16:
            raise ValueError(f"image size {w}x{h} is too small; use at least 16x16 (e.g. 224x128)")
        self.size = (int(w), int(h))
        self.rig = rig or default_rig(self.size)
        self.cams: list[dict] = []
        for name in CAMERAS:
            cam = self.rig[name]
            s2e = transform(cam.translation, cam.rotation)
            e2c = invert(s2e)
            k = cam.intrinsic
            # frustum planes (a, b, c) with a*x + b*y + c*z >= 0 in camera coordinates
            m = 2.0
            fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
            planes = np.array(
                [
                    [0.0, 0.0, 1.0, -NEAR_M],
                    [fx, 0.0, cx + m, 0.0],
                    [-fx, 0.0, w + m - cx, 0.0],
                    [0.0, fy, cy + m, 0.0],
                    [0.0, -fy, h + m - cy, 0.0],
                ]
            )
            # per-pixel ray in the ego frame: where it meets the ground, and its elevation
            uu, vv = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
            rays = np.stack([(uu - cx) / fx, (vv - cy) / fy, np.ones_like(uu)], -1) @ s2e[:3, :3].T
            oz = s2e[2, 3]
            t = np.where(rays[..., 2] < -1e-6, -oz / np.minimum(rays[..., 2], -1e-6), np.inf)
            dist = t * np.hypot(rays[..., 0], rays[..., 1])
            elev = np.arctan2(rays[..., 2], np.hypot(rays[..., 0], rays[..., 1]))
            self.cams.append(
                {
                    "name": name,
                    "K": k,
                    "e2c": e2c,
                    "cam_pos": s2e[:3, 3],
                    "planes": planes,
                    "ground_dist": dist.astype(np.float32),
                    "sky": ~np.isfinite(dist) | (dist > 2000.0),
                    "elev": elev.astype(np.float32),
                }
            )
        self._scene_cache: tuple[tuple, list] | None = None
        self.last_areas: dict[int, float] = {}
        self._noise: np.ndarray | None = None
        self._noise_scaled: tuple[float, np.ndarray] | None = None

    # --- per-scene backgrounds ----------------------------------------------------------------
    def _backgrounds(self, app: Appearance) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Per camera: (ground weight (H, W) f32, layer weight (H, W) f32, layer (H, W, 3) u8)."""
        key = (app.sky_top, app.sky_horizon, app.haze_m)
        if self._scene_cache and self._scene_cache[0] == key:
            return self._scene_cache[1]
        out = []
        top = np.asarray(app.sky_top, np.float32)
        hor = np.asarray(app.sky_horizon, np.float32)
        for c in self.cams:
            e = np.clip(c["elev"] / math.radians(25.0), 0.0, 1.0)[..., None]
            sky = hor * (1 - e) + top * e
            a = 1.0 - np.exp(-np.minimum(c["ground_dist"], 1e4) / app.haze_m)
            a = np.where(c["sky"], 1.0, a).astype(np.float32)
            # the layer blended over the ground: sky where the ray misses it, haze colour elsewhere
            layer = np.where(c["sky"][..., None], sky, hor[None, None] * np.ones_like(sky))
            layer = np.clip(np.round(layer), 0, 255).astype(np.uint8)
            out.append((np.ascontiguousarray(1.0 - a), a, layer))
        self._scene_cache = (key, out)
        return out

    # --- main entry ---------------------------------------------------------------------------
    def render(
        self,
        ego2local: np.ndarray,
        objects: list[RenderObject],
        app: Appearance,
        ground: GroundTexture | None = None,
        rng: np.random.Generator | None = None,
        objects_in_ego_frame: bool = False,
    ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Render every camera.

        ``ego2local`` (4, 4) is the ego pose in the frame of ``ground`` and of the objects' corners
        (unless ``objects_in_ego_frame``). Returns (images, ids): six (H, W, 3) uint8 BGR images and
        six (H, W) int32 instance-id buffers (0 = background), in ``CAMERAS`` order. ``rng`` drives
        the per-frame noise / blur / gain jitter (none when None). Afterwards ``last_areas`` maps
        each drawn id to the summed area (pixels, over the cameras) of the convex hull of its
        projected, frustum-clipped faces: its unoccluded projected area.
        """
        w, h = self.size
        local2ego = np.eye(4) if objects_in_ego_frame else invert(ego2local)
        bgs = self._backgrounds(app)
        light_ego = local2ego[:3, :3] @ app.light_dir if not objects_in_ego_frame else app.light_dir
        prepared = self._prepare(objects, local2ego, app, light_ego)
        images, ids = [], []
        self.last_areas: dict[int, float] = {}
        for cam, (w_ground, w_layer, layer) in zip(self.cams, bgs, strict=True):
            if ground is not None:
                e2c = cam["e2c"]
                h_e2i = cam["K"] @ np.stack([e2c[:3, 0], e2c[:3, 1], e2c[:3, 3]], axis=1)
                l2e = np.array(
                    [
                        [local2ego[0, 0], local2ego[0, 1], local2ego[0, 3]],
                        [local2ego[1, 0], local2ego[1, 1], local2ego[1, 3]],
                        [0.0, 0.0, 1.0],
                    ]
                )
                hom = h_e2i @ l2e @ ground.tex2local()
                g = cv2.warpPerspective(
                    ground.image,
                    hom,
                    (w, h),
                    flags=cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT,
                    borderValue=ground.border,
                )
            else:
                g = np.full((h, w, 3), (90, 100, 100), np.uint8)
            img = cv2.blendLinear(g, layer, w_ground, w_layer)
            idb = np.zeros((h, w), np.int32)
            self._draw_objects(img, idb, cam, prepared, app, light_ego)
            if rng is not None:
                img = self._post(img, app, rng)
            images.append(img)
            ids.append(idb)
        return images, ids

    def _prepare(
        self,
        objects: list[RenderObject],
        local2ego: np.ndarray,
        app: Appearance,
        light_ego: np.ndarray,
    ) -> dict | None:
        """All parts in the ego frame with their face normals, centres and shaded colours."""
        corners, colours, obj_idx, layer = [], [], [], []
        for n, ob in enumerate(objects):
            for p in ob.parts:
                corners.append(p.corners)
                fc = [p.face_colours.get(fi, p.colour) for fi in range(6)]
                colours.append(fc)
                obj_idx.append(n)
                layer.append(p.layer)
        if not corners:
            return None
        c = np.asarray(corners, np.float64) @ local2ego[:3, :3].T + local2ego[:3, 3]  # (P, 8, 3)
        faces = c[:, _FACE_IDX]  # (P, 6, 4, 3)
        nrm = np.cross(faces[:, :, 2] - faces[:, :, 0], faces[:, :, 3] - faces[:, :, 1])
        nrm /= np.maximum(np.linalg.norm(nrm, axis=-1, keepdims=True), 1e-12)
        fc = faces.mean(2)
        centre = c.mean(1)
        flip = ((fc - centre[:, None]) * nrm).sum(-1) < 0
        nrm[flip] *= -1
        shade = app.ambient + app.diffuse * np.maximum(0.0, nrm @ light_ego)
        shade[:, 0] += 0.08
        col = np.minimum(255.0, np.asarray(colours, np.float64) * (shade * app.gain)[..., None])
        return {
            "corners": c,
            "normals": nrm,
            "face_centres": fc,
            "centres": centre,
            "colours": col,
            "obj": np.asarray(obj_idx),
            "layer": np.asarray(layer),
            "ids": np.asarray([ob.id for ob in objects]),
        }

    def _draw_objects(
        self, img, idb, cam, prepared, app: Appearance, light_ego: np.ndarray
    ) -> None:
        if prepared is None:
            return
        e2c = cam["e2c"]
        cam_pos = cam["cam_pos"]
        planes = cam["planes"]
        k = cam["K"]
        c = prepared["corners"]
        cc = c @ e2c[:3, :3].T + e2c[:3, 3]  # (P, 8, 3) camera frame
        dpl = cc @ planes[:, :3].T + planes[:, 3]  # (P, 8, 5)
        obj = prepared["obj"]
        n_obj = len(prepared["ids"])
        # cull whole objects outside one frustum plane
        outside_part = (dpl < 0).all(axis=1)  # (P, 5)
        obj_out = np.ones((n_obj, 5), bool)
        np.logical_and.at(obj_out, obj, outside_part)
        keep_obj = ~obj_out.any(1)
        if not keep_obj.any():
            return
        front = ((cam_pos - prepared["face_centres"]) * prepared["normals"]).sum(
            -1
        ) > 1e-6  # (P, 6)
        fd = dpl[:, _FACE_IDX]  # (P, 6, 4, 5)
        f_in = (fd >= 0).all(axis=(2, 3))
        f_out = (fd < 0).all(axis=2).any(-1)
        fcc = cc[:, _FACE_IDX]  # (P, 6, 4, 3)
        z = np.maximum(fcc[..., 2:3], 1e-6)
        uv_all = (fcc[..., :2] / z) @ k[:2, :2].T + k[:2, 2]  # valid where f_in
        # painter's order: objects far to near, parts by (layer, far to near)
        od = np.zeros(n_obj)
        cnt = np.zeros(n_obj)
        pd = np.linalg.norm(prepared["centres"] - cam_pos, axis=1)
        np.add.at(od, obj, pd)
        np.add.at(cnt, obj, 1)
        od /= np.maximum(cnt, 1)
        order = np.lexsort((-pd, prepared["layer"], -od[obj]))
        areas = self.last_areas
        hulls: dict[int, list[np.ndarray]] = {}
        ids = prepared["ids"]
        cols = prepared["colours"]
        for pi in order:
            o = obj[pi]
            if not keep_obj[o]:
                continue
            oid = int(ids[o])
            for fi in range(6):
                if not front[pi, fi] or f_out[pi, fi]:
                    continue
                if f_in[pi, fi]:
                    uv = uv_all[pi, fi]
                else:
                    poly = clip_polygon(fcc[pi, fi], planes)
                    if poly is None:
                        continue
                    uv = (poly[:, :2] / poly[:, 2:3]) @ k[:2, :2].T + k[:2, 2]
                pts = np.round(uv * 16.0).astype(np.int32).reshape(-1, 1, 2)
                cv2.fillPoly(img, [pts], tuple(cols[pi, fi]), lineType=cv2.LINE_AA, shift=4)
                cv2.fillPoly(idb, [pts], oid, lineType=cv2.LINE_8, shift=4)
                hulls.setdefault(oid, []).append(uv)
        for oid, pts_list in hulls.items():
            hp = np.concatenate(pts_list, 0).astype(np.float32)
            areas[oid] = areas.get(oid, 0.0) + float(cv2.contourArea(cv2.convexHull(hp)))

    def _post(self, img: np.ndarray, app: Appearance, rng: np.random.Generator) -> np.ndarray:
        f = img.astype(np.float32)
        gain = app.gain * rng.uniform(0.95, 1.05) * rng.uniform(0.97, 1.03, 3).astype(np.float32)
        f *= gain
        if rng.random() < app.blur_prob:
            f = cv2.GaussianBlur(f, (3, 3), float(rng.uniform(0.4, 0.9)))
        # sensor noise: a random window of a fixed noise bank (much cheaper than fresh normals)
        w, h = self.size
        if self._noise is None:
            bank = np.random.default_rng(20231).standard_normal(
                (h + 32, w + 32, 3), dtype=np.float32
            )
            self._noise = bank
        dx, dy = (int(v) for v in rng.integers(0, 32, 2))
        noise = self._noise[dy : dy + h, dx : dx + w]
        if rng.random() < 0.5:
            noise = noise[::-1, ::-1]
        f += noise * np.float32(app.noise_sigma)
        return np.clip(f, 0, 255).astype(np.uint8)


def clip_polygon(poly: np.ndarray, planes: np.ndarray) -> np.ndarray | None:
    """Clip a convex or concave polygon (N, 3) against half-spaces ``a x + b y + c z + d >= 0``.

    ``planes`` is (P, 4). Sutherland-Hodgman, vectorised per plane. Returns the clipped polygon
    (M, 3) or None when less than a triangle is left.
    """
    p = np.asarray(poly, dtype=np.float64)
    for pl in planes:
        d = p @ pl[:3] + pl[3]
        inside = d >= 0
        if inside.all():
            continue
        if not inside.any():
            return None
        pn = np.roll(p, -1, axis=0)
        dn = np.roll(d, -1)
        cross = inside != (dn >= 0)
        t = np.where(cross, d / np.where(cross, d - dn, 1.0), 0.0)
        inter = p + t[:, None] * (pn - p)
        out = np.stack([p, inter], axis=1)
        mask = np.stack([inside, cross], axis=1)
        p = out[mask]
        if len(p) < 3:
            return None
    return p


def object_parts(
    cls: str, box: np.ndarray, colour_rgb: tuple[int, int, int], seed: int
) -> list[Part]:
    """The parts of an agent of class ``cls`` with box [x, y, z, w, l, h, yaw] (z = centre).

    Cars: body + glass cabin; trucks: cab + cargo box; buses: one box with a window band;
    pedestrians: legs, torso, head; bicycles: frame + rider; cones: a frustum. Colours are RGB in,
    BGR out.
    """
    x, y, z, w, l, h, yaw = (float(v) for v in box[:7])
    col = (int(colour_rgb[2]), int(colour_rgb[1]), int(colour_rgb[0]))
    glass = (70, 55, 45)
    c, s = math.cos(yaw), math.sin(yaw)
    z0 = z - h / 2

    def sub(
        dx: float, dy: float, zb: float, ww: float, ll: float, hh: float, top: float = 1.0
    ) -> np.ndarray:
        cx, cy = x + c * dx - s * dy, y + s * dx + c * dy
        corners = box_corners(np.array([cx, cy, zb + hh / 2, ww, ll, hh, yaw]))
        if top != 1.0:
            mid = np.array([cx, cy])
            corners[4:, :2] = mid + (corners[4:, :2] - mid) * top
        return corners

    rng = np.random.default_rng(seed)
    if cls == "car":
        hb = h * float(rng.uniform(0.5, 0.6))
        body = Part(sub(0, 0, z0 + 0.15, w, l, hb - 0.15), col)
        wheels = Part(sub(0, 0, z0, w * 0.92, l * 0.85, 0.2), (25, 25, 25))
        cab_l = l * float(rng.uniform(0.45, 0.6))
        cab = Part(
            sub(-l * 0.05, 0, z0 + hb, w * 0.86, cab_l, h - hb, top=0.85),
            glass,
            face_colours={0: col},
            layer=1,
        )
        return [wheels, body, cab]
    if cls == "truck":
        cab_l = min(2.2, l * 0.3)
        cab = Part(
            sub(l / 2 - cab_l / 2, 0, z0 + 0.3, w, cab_l, h * 0.75 - 0.3),
            col,
            face_colours={1: glass},
        )
        cargo_c = (int(rng.integers(150, 240)),) * 3
        cargo = Part(sub(-cab_l / 2 - 0.1, 0, z0 + 0.4, w, l - cab_l - 0.2, h - 0.4), cargo_c)
        chassis = Part(sub(0, 0, z0, w * 0.9, l * 0.95, 0.45), (30, 30, 30))
        return [chassis, cab, cargo]
    if cls == "bus":
        lower = Part(sub(0, 0, z0 + 0.25, w, l, h * 0.5 - 0.25), col)
        band = Part(sub(0, 0, z0 + h * 0.5, w, l, h * 0.35), glass, layer=1)
        roof = Part(sub(0, 0, z0 + h * 0.85, w, l, h * 0.15), col, layer=2)
        wheels = Part(sub(0, 0, z0, w * 0.9, l * 0.9, 0.25), (25, 25, 25))
        return [wheels, lower, band, roof]
    if cls == "pedestrian":
        legs_c = (int(rng.integers(20, 90)), int(rng.integers(20, 70)), int(rng.integers(20, 60)))
        skin = (
            int(rng.integers(60, 140)),
            int(rng.integers(110, 170)),
            int(rng.integers(150, 215)),
        )
        legs = Part(sub(0, 0, z0, w * 0.6, l * 0.45, h * 0.47), legs_c)
        torso = Part(sub(0, 0, z0 + h * 0.47, w * 0.9, l * 0.55, h * 0.38), col, layer=1)
        head = Part(sub(0, 0, z0 + h * 0.85, w * 0.4, l * 0.4, h * 0.15), skin, layer=2)
        return [legs, torso, head]
    if cls == "bicycle":
        frame = Part(sub(0, 0, z0, w * 0.3, l, h * 0.5), (40, 40, 40))
        rider = Part(sub(-0.1, 0, z0 + h * 0.45, w, l * 0.35, h * 0.55), col, layer=1)
        return [frame, rider]
    if cls == "traffic_cone":
        cone = Part(
            sub(0, 0, z0 + 0.05, w * 0.7, l * 0.7, h - 0.05, top=0.2),
            col,
            face_colours={0: (240, 240, 240)},
        )
        base = Part(sub(0, 0, z0, w, l, 0.05), (20, 20, 20))
        return [base, cone]
    return [Part(box_corners(np.asarray(box[:7])), col)]


def paint_ground(town: object, rng: np.random.Generator, res: float) -> GroundTexture:
    """Draw the town's ground (grass, sidewalks, asphalt, paint, crossings) into a texture."""
    from shapely.geometry import MultiPolygon

    x0, y0, x1, y1 = town.bounds  # type: ignore[attr-defined]
    wn, hn = int(math.ceil((x1 - x0) / res)), int(math.ceil((y1 - y0) / res))
    grass = rng.random() < 0.6
    g_col = (np.array([60, 120, 90]) if grass else np.array([90, 120, 140])) + rng.normal(0, 10, 3)
    asphalt = np.full(3, rng.uniform(70, 110)) + rng.normal(0, 4, 3)
    side = np.full(3, rng.uniform(150, 190)) + rng.normal(0, 6, 3)
    img = np.empty((hn, wn, 3), np.uint8)
    img[:] = np.clip(g_col, 0, 255).astype(np.uint8)

    def to_px(poly: np.ndarray) -> np.ndarray:
        p = (np.asarray(poly)[:, :2] - [x0, y0]) / res
        return np.round(p * 16).astype(np.int32).reshape(-1, 1, 2)

    def fill(geom, colour) -> None:
        geoms = geom.geoms if isinstance(geom, MultiPolygon) else [geom]
        for gg in geoms:
            if gg.is_empty:
                continue
            rings = [to_px(np.asarray(gg.exterior.coords))] + [
                to_px(np.asarray(i.coords)) for i in gg.interiors
            ]
            cv2.fillPoly(
                img, rings, tuple(float(v) for v in np.clip(colour, 0, 255)), cv2.LINE_AA, 4
            )

    fill(town.drivable.buffer(3.0, quad_segs=6), side)  # type: ignore[attr-defined]
    fill(town.drivable, asphalt)  # type: ignore[attr-defined]
    # low-frequency blotches for texture
    small = rng.normal(0, 1, (max(2, hn // 40), max(2, wn // 40), 1)).astype(np.float32)
    blot = cv2.resize(small, (wn, hn), interpolation=cv2.INTER_LINEAR)[..., None] * 6.0
    img = np.clip(img.astype(np.float32) + blot, 0, 255).astype(np.uint8)
    white = (235, 235, 235)
    yellow = (40, 200, 230) if rng.random() < 0.5 else white
    px_w = max(1, int(round(0.15 / res)))

    def line(a: np.ndarray, b: np.ndarray, colour, width: int = px_w) -> None:
        pa = tuple(int(v) for v in np.round((a - [x0, y0]) / res * 16))
        pb = tuple(int(v) for v in np.round((b - [x0, y0]) / res * 16))
        cv2.line(img, pa, pb, colour, width, cv2.LINE_AA, 4)

    for seg in town.center_lines:  # type: ignore[attr-defined]
        a, b = seg
        d = (b - a) / np.linalg.norm(b - a)
        p = np.array([-d[1], d[0]]) * 0.15
        line(a + p, b + p, yellow)
        line(a - p, b - p, yellow)
    for seg in town.dashed_lines:  # type: ignore[attr-defined]
        a, b = seg
        length = float(np.linalg.norm(b - a))
        d = (b - a) / length
        s = 0.0
        while s < length:
            line(a + d * s, a + d * min(s + 3.0, length), white)
            s += 9.0
    for seg in town.stop_lines:  # type: ignore[attr-defined]
        line(seg[0], seg[1], white, max(1, int(round(0.4 / res))))
    for poly, d in zip(town.ped_crossings, town.crossing_dirs, strict=True):  # type: ignore[attr-defined]
        q0 = (poly[0] + poly[3]) / 2  # near edge centre
        q1 = (poly[1] + poly[2]) / 2
        p = np.array([d[1], -d[0]])
        half = float(np.linalg.norm(poly[0] - poly[3]) / 2)
        t = -half + 0.5
        while t < half - 0.3:
            stripe = np.array([q0 + p * t, q1 + p * t, q1 + p * (t + 0.5), q0 + p * (t + 0.5)])
            cv2.fillPoly(img, [to_px(stripe)], white, cv2.LINE_AA, 4)
            t += 1.0
    border = tuple(int(v) for v in np.clip(g_col, 0, 255))
    return GroundTexture(img, x0, y0, res, border)  # type: ignore[arg-type]
