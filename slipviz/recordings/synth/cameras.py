"""Hand camera and head RGB-D camera renderers.

Cheap 2.5-D scenes drawn with numpy/cv2: periodic background textures that
scroll with the robot's motion (so the view wraps around for long rotations),
the arm and fingers fixed to the robot, the object as a pre-rendered sprite
that falls out of the fingers under gravity, and in the disturbance condition
a monitor with changing video-like content and people walking past. Depth is
composed from the same layers (wall, floor by geometry, people, arm, object)
with sensor noise and invalid (0) pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from slipviz.recordings.synth.params import TrialSpec
from slipviz.recordings.synth.scene import Motion, ObjectModel, TrialTiming, fall_distance

HEAD_DISTANCE_M = 0.65  # gripper to the head camera
NOISE_BANK = 6  # pre-drawn noise frames, picked at random per frame (drawing fresh noise costs more than the scene)


def _periodic_noise(rng: np.random.Generator, h: int, w: int, cutoff: float) -> np.ndarray:
    """Smooth noise in [0, 1] that tiles seamlessly (FFT low-pass of white noise)."""
    spec = np.fft.rfft2(rng.standard_normal((h, w)))
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    spec *= np.exp(-(fx * fx + fy * fy) / (2 * cutoff * cutoff))
    out = np.fft.irfft2(spec, s=(h, w))
    out -= out.min()
    return out / max(float(out.max()), 1e-9)


def _texture(rng: np.random.Generator, h: int, w: int, base: np.ndarray, kind: str) -> np.ndarray:
    """A periodic RGB uint8 texture: wall (posters, doors), floor (planks) or room (furniture)."""
    smooth = _periodic_noise(rng, h, w, 0.02)[..., None]
    fine = _periodic_noise(rng, h, w, 0.25)[..., None]
    img = base[None, None, :] * (0.75 + 0.35 * smooth + 0.12 * (fine - 0.5))
    if kind == "floor":
        planks = max(4, w // 12)
        img[:, ::planks] *= 0.7
        img *= (1 + 0.08 * np.sin(np.arange(w) * 2 * np.pi / planks * 0.5))[None, :, None]
    count = 3 if kind == "floor" else 6
    for _ in range(count):  # posters, doors, furniture: strong edges that make motion visible
        cw, ch = int(rng.uniform(0.08, 0.25) * w), int(rng.uniform(0.15, 0.6) * h)
        x0, y0 = int(rng.integers(0, w)), int(rng.integers(0, max(1, h - ch)))
        color = rng.uniform(30, 230, 3)
        xs = np.arange(x0, x0 + cw) % w
        img[y0 : y0 + ch, xs] = img[y0 : y0 + ch, xs] * 0.3 + color * 0.7
    return np.clip(img, 0, 255).astype(np.uint8)


def render_sprite(
    obj: ObjectModel, width_px: int, rng: np.random.Generator, angle_deg: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The object as RGB float32 (h, w, 3) and alpha float32 (h, w), `width_px` wide, rotated by `angle_deg` (random when None)."""
    ow, oh = obj.size_m
    w = max(4, int(width_px))
    h = max(4, int(round(width_px * oh / ow)))
    pad = max(2, int(0.15 * max(w, h)))
    H, W = h + 2 * pad, w + 2 * pad
    color = np.zeros((H, W, 3), np.float32)
    alpha = np.zeros((H, W), np.float32)
    base = np.array(obj.color, np.float32)
    accent = np.array(obj.accent, np.float32)
    x0, y0, x1, y1 = pad, pad, pad + w, pad + h
    fine = _periodic_noise(rng, H, W, 0.3)
    if obj.shape in ("box", "bar", "bag"):
        cv2.rectangle(alpha, (x0, y0), (x1 - 1, y1 - 1), 1.0, -1)
        color[:] = base
        if obj.shape == "box":  # a label and lines of print
            cv2.rectangle(color, (x0 + w // 6, y0 + h // 5), (x1 - w // 6, y0 + h // 2), accent.tolist(), -1)
            for k in range(3):
                y = y0 + int(h * (0.6 + 0.1 * k))
                cv2.line(color, (x0 + w // 5, y), (x1 - w // 4, y), (accent * 0.6).tolist(), max(1, h // 40))
        elif obj.shape == "bar":  # eraser: felt at the bottom
            cv2.rectangle(color, (x0, y0 + int(h * 0.6)), (x1 - 1, y1 - 1), accent.tolist(), -1)
        else:  # cookie bag: stripes and crinkles
            for k in range(0, w, max(2, w // 6)):
                cv2.line(color, (x0 + k, y0), (x0 + k, y1 - 1), accent.tolist(), max(1, w // 24))
            color *= (0.8 + 0.4 * fine)[..., None]
    elif obj.shape == "blob":  # furry toy: soft round body, fur noise
        cv2.ellipse(alpha, (((x0 + x1) / 2, (y0 + y1) / 2), (w, h), 0), 1.0, -1)
        color[:] = base
        color *= (0.6 + 0.8 * fine)[..., None]
        cv2.circle(color, (x0 + w // 3, y0 + h // 4), max(1, w // 14), (10, 10, 10), -1)
        cv2.circle(color, (x1 - w // 3, y0 + h // 4), max(1, w // 14), (10, 10, 10), -1)
    elif obj.shape == "cylinder":  # cup, bottle: shading across the round surface
        cv2.rectangle(alpha, (x0, y0), (x1 - 1, y1 - 1), 1.0, -1)
        shade = 0.55 + 0.6 * np.sin(np.linspace(0.15, np.pi - 0.15, W))
        color[:] = base[None, None, :] * shade[None, :, None]
        band = (y0 + int(h * 0.35), y0 + int(h * 0.6))
        cv2.rectangle(color, (x0, band[0]), (x1 - 1, band[1]), accent.tolist(), -1)
    else:  # plate: an ellipse seen at an angle, with a rim
        cv2.ellipse(alpha, (((x0 + x1) / 2, (y0 + y1) / 2), (w, int(h * 0.55)), 0), 1.0, -1)
        color[:] = base
        cv2.ellipse(color, (((x0 + x1) / 2, (y0 + y1) / 2), (int(w * 0.7), int(h * 0.35)), 0), accent.tolist(), max(1, w // 20))
    alpha = cv2.GaussianBlur(alpha, (3, 3), 0)
    angle = rng.normal(0.0, 6.0) if angle_deg is None else angle_deg
    m = cv2.getRotationMatrix2D((W / 2, H / 2), angle, 1.0)
    color = cv2.warpAffine(color, m, (W, H), flags=cv2.INTER_LINEAR)
    alpha = cv2.warpAffine(alpha, m, (W, H), flags=cv2.INTER_LINEAR)
    return color, alpha


def _composite(frame: np.ndarray, sprite: np.ndarray, alpha: np.ndarray, cx: float, cy: float) -> tuple[slice, slice, np.ndarray] | None:
    """Alpha-blend a sprite centred at (cx, cy) into `frame` in place; returns where, for the depth layer."""
    sh, sw = alpha.shape
    x0, y0 = int(round(cx - sw / 2)), int(round(cy - sh / 2))
    fh, fw = frame.shape[:2]
    fx0, fy0, fx1, fy1 = max(x0, 0), max(y0, 0), min(x0 + sw, fw), min(y0 + sh, fh)
    if fx0 >= fx1 or fy0 >= fy1:
        return None
    a = alpha[fy0 - y0 : fy1 - y0, fx0 - x0 : fx1 - x0]
    s = sprite[fy0 - y0 : fy1 - y0, fx0 - x0 : fx1 - x0]
    region = frame[fy0:fy1, fx0:fx1].astype(np.float32)
    frame[fy0:fy1, fx0:fx1] = (region * (1 - a[..., None]) + s * a[..., None]).astype(np.uint8)
    return slice(fy0, fy1), slice(fx0, fx1), a


@dataclass
class _Person:
    start_s: float
    speed: float  # image widths per second, signed
    depth_m: float  # distance from the head camera when the walk starts
    shirt: tuple
    pants: tuple
    approach_mps: float = 0.0  # radial part of the walk (+ away from the robot): people do not keep their distance
    stride_hz: float = 0.0  # gait: legs and arms swing, the body bobs
    stride_phase: float = 0.0

    def depth_at(self, t: float) -> float:
        """Distance at time t: the walk's radial part, bounded by the room (walls ~3 m away, nobody walks through the robot)."""
        return float(np.clip(self.depth_m + self.approach_mps * (t - self.start_s), 0.3, 3.0))

    def swing(self, t: float) -> float:
        """-1 .. 1 over a stride."""
        return float(np.sin(2 * np.pi * self.stride_hz * t + self.stride_phase))


class CameraRig:
    """Renders the hand and head cameras of one trial; frames must be asked for in time order."""

    def __init__(self, spec: TrialSpec, obj: ObjectModel, timing: TrialTiming, motion: Motion):
        p = spec.params
        self.p, self.obj, self.timing, self.motion, self.spec = p, obj, timing, motion, spec
        self.W, self.H = p.width, p.height
        W, H = self.W, self.H
        rng = spec.rng("cameras")  # this trial: noise, pose, grasp, lighting, people
        scene = spec.scene_rng("cameras")  # the lab: the same for every trial of the set
        look = spec.scene_rng(f"object/{spec.object}")  # the object: the same across its trials
        self.rng = rng
        self.gain = 1.0 + rng.uniform(-p.lighting_jitter, p.lighting_jitter)
        self.tint = 1.0 + rng.normal(0, p.tint_jitter, 3)
        # noise banks: a few pre-drawn frames reused at random offsets
        self.color_noise = rng.normal(0, p.image_noise, (NOISE_BANK, H, W, 3)).astype(np.float32)
        # structured-light depth noise is blocky (correlation windows), not per pixel
        coarse = rng.normal(0, 1.0, (NOISE_BANK, max(1, H // 6), max(1, W // 6))).astype(np.float32)
        self.depth_noise = np.stack([cv2.resize(c, (W, H), interpolation=cv2.INTER_NEAREST) for c in coarse])
        holes = (rng.random((NOISE_BANK, max(1, H // 3), max(1, W // 3))) < p.depth_hole_fraction).astype(np.uint8)
        self.holes = np.stack([cv2.resize(h, (W, H), interpolation=cv2.INTER_NEAREST) for h in holes]).astype(bool)
        # the robot is put back at the start spot by hand: a few cm and degrees off each time
        self.start_offset = (rng.normal(0, p.pose_jitter_m), rng.normal(0, p.pose_jitter_m), rng.normal(0, p.pose_jitter_rad))

        # hand camera: the room ahead of the gripper, the object between the fingers
        self.hand_bg = _texture(scene, 2 * H, 2 * W, scene.uniform(90, 190, 3), "room")
        lo, hi = p.hand_object_px
        hand_px = float(np.clip(W * 0.6 * obj.size_m[0] / p.hand_distance_m, lo * W, hi * W))
        self.hand_sprite = render_sprite(obj, int(hand_px * look.uniform(0.95, 1.05)), look, rng.normal(0.0, 4.0))
        self.hand_obj_xy = (W / 2 + rng.normal(0, p.grasp_jitter * W), H * p.hand_grasp_row + rng.normal(0, p.grasp_jitter * H))
        self.hand_px_per_m = W * 0.6 / p.hand_distance_m
        self.hand_half_grip = hand_px / 2

        # head camera: wall above the horizon, floor below, furniture, arm from the right
        self.horizon = int(H * scene.uniform(0.3, 0.4))
        self.wall = _texture(scene, H, 3 * W, scene.uniform(150, 220, 3), "wall")
        self.floor = _texture(scene, 2 * H, 3 * W, scene.uniform(80, 150, 3), "floor")
        self.wall_depth_m = scene.uniform(2.6, 3.4)
        rows = np.arange(H, dtype=np.float32)
        # flat floor seen from ~1 m height: depth grows towards the horizon
        below = np.maximum(rows - self.horizon, 1.0) / (H - self.horizon)
        self.floor_depth = np.minimum(0.9 / below ** 0.9, self.wall_depth_m).astype(np.float32)
        # tables, shelves, chairs standing on the floor: depth edges that scroll when the robot moves
        self.furniture = [
            (
                scene.uniform(0, 3 * W),  # centre on the periodic strip
                scene.uniform(0.08, 0.3) * W,  # width
                scene.uniform(0.05, 0.3) * H,  # height above the horizon
                scene.uniform(1.3, self.wall_depth_m - 0.3),  # distance
                tuple(scene.uniform(30, 200, 3).tolist()),
            )
            for _ in range(int(scene.integers(p.furniture[0], p.furniture[1] + 1)))
        ]
        self.head_obj_px = max(4, int(W * 0.9 * obj.size_m[0] / HEAD_DISTANCE_M))
        self.head_sprite = render_sprite(obj, self.head_obj_px, look, rng.normal(0.0, 4.0))
        grip = (W * scene.uniform(0.45, 0.55), H * scene.uniform(0.38, 0.48))
        self.grip_xy = (grip[0] + rng.normal(0, 0.01 * W), grip[1] + rng.normal(0, 0.01 * H))
        land_row = H * scene.uniform(0.8, 0.9) + rng.normal(0, 0.02 * H)
        self.land_xy = (self.grip_xy[0] + rng.normal(0, 0.03 * W), land_row)
        self.arm_depth_m = HEAD_DISTANCE_M + scene.uniform(-0.03, 0.05) + rng.normal(0, 0.005)
        self.disturbance = spec.condition == "disturbance"
        # in view at the start (the robot faces the monitor, as in the paper); motion may scroll it away
        self.monitor = (int(scene.integers(0, int(W * 0.6))), int(H * 0.05), int(W * 0.35), int(H * 0.26))
        n_people = int(rng.integers(p.people[0], p.people[1] + 1)) if self.disturbance else 0
        self.people = []
        for _ in range(n_people):
            start, direction, walk = rng.uniform(-1.0, timing.duration_s - 1.0), rng.choice([-1, 1]), rng.uniform(*p.people_speed_mps)
            distance = rng.uniform(*p.people_depth_m)
            # across the view at their distance: the head camera's ~58 degree field is 1.1 x distance wide, so
            # somebody brushing past crosses it in a fraction of a second and somebody farther away lingers
            speed = direction * walk / (1.1 * distance)
            self.people.append(_Person(start, speed, distance, tuple(rng.uniform(20, 230, 3).tolist()),
                                       tuple(rng.uniform(10, 90, 3).tolist())))
        self._monitor_frame = -1
        self._monitor_img = None

        # what motion and disturbance do to the pictures (drawn last: the scene above stays as it was)
        self.ae_waves = [(rng.uniform(0.5, 1.0), rng.uniform(0.4, 1.6), rng.uniform(0, 2 * np.pi)) for _ in range(2)]
        self.ae_norm = sum(a for a, _, _ in self.ae_waves)
        self.shot_light = rng.uniform(-1.0, 1.0, int(timing.duration_s * 8) + 2)  # room light per video shot
        sideways = rng.random() < p.hand_sideways_fraction
        angle = rng.choice([-1.0, 1.0]) * rng.uniform(0.7, 1.35) if sideways else rng.normal(0.0, 0.15)
        self.hand_fall_dir = (float(np.sin(angle)), float(np.cos(angle)))
        self.hand_occlusion = rng.uniform(*p.hand_occlusion)
        self.hole_field = rng.random((NOISE_BANK, max(1, H // 3), max(1, W // 3))).astype(np.float32)
        # the monitor is a coloured light to one side: each video shot tints the near scene (object, fingers) in
        # its own colour, strongest on the monitor's side (drawn last: the draws above stay as they were)
        if self.disturbance and p.monitor_on:
            self.shot_tint = rng.uniform(-1.0, 1.0, (len(self.shot_light), 3)).astype(np.float32)
            side = np.linspace(0.2, 1.0, W, dtype=np.float32)
            self.monitor_side = (side if rng.random() < 0.5 else side[::-1])[None, :, None]
        if p.people_gait:  # how the people walk (drawn last: the draws above stay as they were)
            for person in self.people:
                walk = abs(person.speed) * 1.1 * person.depth_m  # their speed across the view, m/s
                heading = rng.uniform(-p.people_heading_rad, p.people_heading_rad)
                person.approach_mps = walk * float(np.tan(heading))
                person.stride_hz = 0.6 + 1.8 * walk  # cadence grows with speed: ~1 Hz strolling, ~2 Hz walking briskly
                person.stride_phase = rng.uniform(0, 2 * np.pi)

    # -- shared geometry ------------------------------------------------------------------

    def _opening(self, t: float) -> float:
        """0 closed .. 1 fully open."""
        return float(np.clip((t - self.timing.gripper_open_s) / self.p.gripper_open_time_s, 0.0, 1.0))

    def _fall(self, t: float) -> float:
        """Metres the object has fallen below the fingers (a failed trial slips a little and stays)."""
        since = t - self.timing.release_s
        if since <= 0:
            return 0.0
        if self.timing.failed:
            return 0.012 * min(1.0, since / 0.1)
        return min(float(fall_distance(self.obj, since)), self.timing.fall_height_m)

    def _shifts(self, t: float, px_per_m: float) -> tuple[float, float]:
        """Background scroll (dx, dy) in pixels from the robot's travel and turning."""
        x, y, yaw = self.motion.at(np.array([t]), "pose")[0] + np.asarray(self.start_offset)
        dx = (-y * px_per_m + yaw * self.p.rotation_px_per_rad * self.W)
        dy = x * px_per_m
        if self.motion.moving:
            shake = self.motion.at(np.array([t]), "vibration")[0] * self.p.camera_shake_px * self.W / 160 * 0.6
            dx, dy = dx + shake[1], dy + shake[0]
        return dx, dy

    def _activity(self, t: float) -> float:
        return float(self.motion.at(np.array([t]), "activity")[0]) if self.motion.moving else 0.0

    def _exposure(self, t: float) -> float:
        """Brightness factor: the auto exposure hunts while the view scrolls; the monitor's video lights the room."""
        swing = self.p.auto_exposure_standing + self.p.auto_exposure_swing * self._activity(t)
        wave = sum(a * np.sin(2 * np.pi * f * t + ph) for a, f, ph in self.ae_waves) / self.ae_norm
        light = 1.0
        if self.disturbance and self.p.monitor_on:
            light += self.p.monitor_light * self.shot_light[min(int(t * 8), len(self.shot_light) - 1)]
        return float((1.0 + swing * wave) * light)

    def _smear(self, img: np.ndarray, t: float, px_per_m: float) -> np.ndarray:
        """Motion blur of the scrolling background over the exposure time, plus the arm's shake."""
        if not self.motion.moving:
            return img
        dx1, dy1 = self._shifts(t, px_per_m)
        dx0, dy0 = self._shifts(max(t - self.p.exposure_s, 0.0), px_per_m)
        shake = float(np.linalg.norm(self.motion.at(np.array([t]), "vibration")[0])) * self.p.shake_blur * self.W / 160
        kx, ky = int(round(abs(dx1 - dx0) + shake)), int(round(abs(dy1 - dy0) + shake))
        if kx < 2 and ky < 2:
            return img
        return cv2.blur(img, (max(kx, 1), max(ky, 1)))

    def _finish(self, frame: np.ndarray, t: float = 0.0, metering: float = 1.0) -> np.ndarray:
        gain = self.gain * self.tint * self._exposure(t) * metering
        if self.disturbance and self.p.monitor_on:
            shot = self.shot_tint[min(int(t * 8), len(self.shot_tint) - 1)]
            gain = gain * (1.0 + self.p.monitor_colour * self.monitor_side * shot)
        noisy = frame.astype(np.float32) * gain + self.color_noise[self.rng.integers(NOISE_BANK)]
        return np.clip(noisy, 0, 255).astype(np.uint8)

    def _person_x(self, person: _Person, t: float, dx: float) -> float:
        px = ((t - person.start_s) * person.speed * self.W) % (2 * self.W) - self.W / 2 - dx * 0.3
        return self.W - px if person.speed < 0 else px

    # -- hand camera ------------------------------------------------------------------------

    def hand(self, t: float) -> np.ndarray:
        """RGB uint8 (H, W, 3)."""
        W, H = self.W, self.H
        dx, dy = self._shifts(t, self.p.hand_background_px_per_m * W)
        bh, bw = self.hand_bg.shape[:2]
        ys = (np.arange(H) + int(round(dy)) + H // 2) % bh
        xs = (np.arange(W) + int(round(dx)) + W // 2) % bw
        frame = np.ascontiguousarray(self.hand_bg[ys][:, xs])
        metering = 1.0
        shade = None
        if self.disturbance and self.p.hand_people:  # people crossing the room ahead, seen at arm height
            room = float(frame.mean())
            cols = np.arange(W, dtype=np.float32)
            for person in self.people:
                px = (self._person_x(person, t, dx) - W / 2) * 1.4 + W / 2
                distance = person.depth_at(t)
                bw = int(0.5 * W / distance)
                if distance < 0.7:  # brushing past the hand: their shadow falls across the fingers and the object
                    band = self.p.people_shadow * np.exp(-(((cols - px) / max(bw, 1)) ** 2))
                    shade = (1.0 - band) if shade is None else shade * (1.0 - band)
                split = int(H * (0.45 + 0.1 / distance))
                cv2.rectangle(frame, (int(px) - bw // 2, 0), (int(px) + bw // 2, split), person.shirt, -1)
                cv2.rectangle(frame, (int(px) - bw // 3, split), (int(px) + bw // 3, H), person.pants, -1)
            # the auto exposure meters the whole view: a near person's dark or bright clothes filling the background
            # brighten or darken everything, the held object too
            metering = (room / max(float(frame.mean()), 1.0)) ** self.p.hand_metering
        frame = self._smear(frame, t, self.p.hand_background_px_per_m * W)
        cx, cy = self.hand_obj_xy
        fall_px = self._fall(t) * self.hand_px_per_m
        drift = 0.0
        if self.timing.failed and t > self.timing.release_s:
            drift = 0.08 * W * min(1.0, (t - self.timing.release_s) / 0.15)
        sprite, alpha = self.hand_sprite
        sx, sy = self.hand_fall_dir
        _composite(frame, sprite, alpha, cx + drift + sx * fall_px, cy + sy * fall_px)
        if self.hand_occlusion > 0:  # the palm's edge hides part of the held object (and where it falls)
            top = int(H * (1.0 - self.hand_occlusion))
            cv2.rectangle(frame, (0, top), (W, H), (38, 38, 42), -1)
        # fingers: dark pads from the bottom corners, moving apart as the hand opens
        gap = self.hand_half_grip + 2 + self._opening(t) * 0.3 * W
        for side in (-1, 1):
            inner = cx + side * gap
            outer = inner + side * 0.25 * W
            pts = np.array([[inner, H * 0.25], [outer, H * 0.2], [outer, H], [inner, H]], np.int32)
            cv2.fillConvexPoly(frame, pts, (45, 45, 50))
        if shade is not None:
            frame = (frame * shade[None, :, None]).astype(np.uint8)
        return self._finish(frame, t, metering)

    def _draw_person(self, frame: np.ndarray, depth: np.ndarray, person: _Person, px: float, t: float) -> None:
        """A person standing on the floor at `px`, drawn where they are nearer than what is already there."""
        W, H, hz = self.W, self.H, self.horizon
        distance = person.depth_at(t)
        # feet on the floor row at their distance, the horizon at camera height (~1 m), so a 1.7 m person
        # rises 0.7 of that span above it
        metre = (H - hz) * (0.9 / distance) ** (1 / 0.9)
        swing = person.swing(t)
        bob = 0.02 * metre * abs(swing)  # the body rises at mid-stance
        foot = hz + metre
        top = hz - 0.7 * metre - bob
        bw = int(0.45 * metre)
        hip = int(hz + 0.1 * metre - bob)
        head_r = max(2, int(0.11 * metre))
        shape = np.zeros((H, W), np.uint8)  # 1 legs, 2 body, 3 head
        stride = 0.18 * metre * swing if person.stride_hz else 0.0
        leg = max(1, bw // 6)
        if person.stride_hz:  # two legs, scissoring with the stride
            for side in (-1, 1):
                x_foot = px + side * stride
                cv2.fillConvexPoly(shape, np.array([[px - leg, hip], [px + leg, hip], [x_foot + leg, foot], [x_foot - leg, foot]], np.int32), 1)
        else:
            cv2.rectangle(shape, (int(px) - bw // 3, hip), (int(px) + bw // 3, int(foot)), 1, -1)
        cv2.rectangle(shape, (int(px) - bw // 2, int(top) + 2 * head_r), (int(px) + bw // 2, hip), 2, -1)
        if person.stride_hz:  # arms swing against the legs
            shoulder = int(top) + 2 * head_r
            for side in (-1, 1):
                x_hand = px + side * bw / 2 - side * stride * 0.6
                x0 = px + side * bw / 2
                cv2.fillConvexPoly(shape, np.array([[x0, shoulder], [x0 + side * leg, shoulder], [x_hand + side * leg, hip + 0.05 * metre], [x_hand, hip + 0.05 * metre]], np.int32), 2)
        cv2.circle(shape, (int(px), int(top) + head_r), head_r, 3, -1)
        # in front where nearer than the scene (holes: the IR shadow of what is behind says nothing)
        seen = (shape > 0) & ((depth <= 0) | (depth > distance))
        if not seen.any():
            return
        for part, colour in ((1, person.pants), (2, person.shirt), (3, (200, 160, 140))):
            frame[seen & (shape == part)] = colour
        depth[seen] = distance
        # mixed pixels on a moving person's outline give no depth
        for edge in (int(px) - bw // 2, int(px) + bw // 2):
            rows = slice(max(int(top), 0), max(int(foot), 0))
            cols = slice(max(edge - 2, 0), max(edge + 2, 0))
            band = depth[rows, cols]
            band[(self.rng.random(band.shape) < self.p.depth_edge_holes) & seen[rows, cols]] = 0.0

    # -- head RGB-D -------------------------------------------------------------------------

    def _monitor_content(self, t: float, w: int, h: int) -> np.ndarray:
        frame_no = int(t * 8)  # the video changes shots/contents at ~8 Hz
        if frame_no != self._monitor_frame:
            grid = self.rng.uniform(0, 255, (3, 4, 3)).astype(np.float32)
            self._monitor_img = cv2.resize(grid, (w, h), interpolation=cv2.INTER_LINEAR)
            self._monitor_frame = frame_no
        sweep = (0.7 + 0.3 * np.sin(np.linspace(0, 6.28, w)[None, :, None] + t * 5)).astype(np.float32)
        return np.clip(self._monitor_img * sweep, 0, 255).astype(np.uint8)

    def head(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """RGB uint8 (H, W, 3) and depth uint16 millimetres (H, W), 0 = no reading."""
        W, H, hz = self.W, self.H, self.horizon
        dx, dy = self._shifts(t, self.p.head_background_px_per_m * W)
        xs = (np.arange(W) + int(round(dx))) % self.wall.shape[1]
        frame = np.empty((H, W, 3), np.uint8)
        frame[:hz] = self.wall[:hz][:, xs]
        fy = (np.arange(hz, H) - int(round(dy))) % self.floor.shape[0]
        frame[hz:] = self.floor[fy][:, xs]
        x_travel = float(self.motion.at(np.array([t]), "pose")[0][0])
        depth = np.empty((H, W), np.float32)
        depth[:hz] = max(self.wall_depth_m - x_travel, 1.0)
        depth[hz:] = self.floor_depth[hz:, None]
        strip = self.wall.shape[1]
        for centre, width, above, distance, colour in self.furniture:
            d = max(distance - x_travel, 0.8)
            # it stands on the floor: its foot is the floor row at its distance
            foot = hz + (H - hz) * (0.9 / d) ** (1 / 0.9)
            top = hz - above * 1.8 / d
            sx = (centre - dx) % strip
            for x in (sx, sx - strip):
                x0, x1 = int(x - width / 2), int(x + width / 2)
                if x1 < 0 or x0 >= W:
                    continue
                cv2.rectangle(frame, (x0, int(top)), (x1, int(foot)), colour, -1)
                cv2.rectangle(frame, (x0, int(top)), (x1, int(top) + 2), tuple(c * 0.6 for c in colour), -1)
                cv2.rectangle(depth, (x0, int(top)), (x1, int(foot)), float(d), -1)

        if self.disturbance:
            mx, my, mw, mh = self.monitor
            sx = int((mx - dx) % self.wall.shape[1])
            if sx > self.wall.shape[1] - mw:
                sx -= self.wall.shape[1]
            x0, x1 = max(sx, 0), min(sx + mw, W)
            if x0 < x1:
                content = self._monitor_content(t, mw, mh)
                cv2.rectangle(frame, (x0 - 2, my - 2), (x1 + 1, my + mh + 1), (15, 15, 15), -1)
                frame[my : my + mh, x0:x1] = content[:, x0 - sx : x1 - sx]
                depth[my : my + mh, x0:x1] -= 0.06
                depth[my : my + mh // 4, x0 : x0 + (x1 - x0) // 3] = 0.0  # glossy screen: no IR return
        # the arm and the gripper (fixed to the robot, swaying a little)
        sway = self.motion.at(np.array([t]), "vibration")[0] * 0.3 if self.motion.moving else np.zeros(3)
        gx, gy = self.grip_xy[0] + sway[1], self.grip_xy[1] + sway[0]
        half = self.head_obj_px / 2 + 1 + self._opening(t) * 0.12 * W
        arm = np.array([[W, gy - 0.16 * H], [gx + half, gy - 0.12 * H], [gx + half, gy - 0.02 * H], [W, gy + 0.14 * H]], np.int32)
        cv2.fillConvexPoly(frame, arm, (215, 215, 215))
        cv2.fillConvexPoly(depth, arm, float(self.arm_depth_m + 0.1))
        # object: held between the fingers, then falling to the floor (where it stays, world-fixed)
        fall_m = self._fall(t)
        if self.timing.failed:  # caught: slips a few pixels and hangs there
            fallen = 0.0
            ox, oy = gx, gy + fall_m * 0.9 * W / HEAD_DISTANCE_M
        else:
            fallen = fall_m / max(self.timing.fall_height_m, 1e-6)
            ox = gx + (self.land_xy[0] - gx) * fallen
            oy = gy + (self.land_xy[1] - gy) * fallen
        if not self.timing.failed and t > self.timing.impact_s:
            ddx, ddy = self._shifts(self.timing.impact_s, self.p.head_background_px_per_m * W)
            ox, oy = ox - (dx - ddx), oy + (dy - ddy)
        sprite, alpha = self.head_sprite
        where = _composite(frame, sprite, alpha, ox, oy)
        if where is not None:
            rows, cols, a = where
            obj_depth = self.arm_depth_m + (self.floor_depth[min(int(oy), H - 1)] - self.arm_depth_m) * fallen
            region = depth[rows, cols]
            depth[rows, cols] = np.where(a > 0.5, obj_depth, region)
            shadow = max(cols.start - 2, 0)  # IR shadow on the object's left edge
            depth[rows, shadow : cols.start + 1] = 0.0
        for side in (-1, 1):  # fingertips
            fx = int(gx + side * half)
            cv2.rectangle(frame, (fx - 2, int(gy - 0.08 * H)), (fx + 2, int(gy + 0.06 * H)), (40, 40, 40), -1)
            cv2.rectangle(depth, (fx - 2, int(gy - 0.08 * H)), (fx + 2, int(gy + 0.06 * H)), float(self.arm_depth_m), -1)

        if self.disturbance:  # people last, z-tested: one walking nearer than the arm or the falling object hides it
            for person in self.people:
                self._draw_person(frame, depth, person, self._person_x(person, t, dx), t)

        k = self.rng.integers(NOISE_BANK)
        activity = self._activity(t)
        noisy = depth * (1.0 + 0.004 * (1.0 + self.p.depth_motion_noise * activity) * depth * self.depth_noise[k])
        step = 0.0028 * noisy * noisy  # disparity quantisation: steps grow with the square of the range
        noisy = np.round(noisy / np.maximum(step, 1e-3)) * np.maximum(step, 1e-3)
        noisy[self.holes[k]] = 0.0
        if activity > 0:  # the projected IR pattern smears while the head moves: more invalid blocks
            field = self.hole_field[self.rng.integers(NOISE_BANK)] < self.p.depth_motion_holes * activity
            noisy[cv2.resize(field.astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST).astype(bool)] = 0.0
        noisy[noisy < self.p.depth_min_range_m] = 0.0  # structured light reads nothing closer than its minimum range
        depth_mm = np.clip(noisy * 1000.0, 0, 65535).astype(np.uint16)
        frame = self._smear(frame, t, self.p.head_background_px_per_m * W)
        return self._finish(frame, t), depth_mm
