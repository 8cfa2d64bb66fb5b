"""A rectangular plastic watering can: green tank, yellow filler cap, long spout with a rose, a rear handle."""
from __future__ import annotations

import cv2
import numpy as np

from .model import Material, ObjectModel, Part, assemble
from .skins import circle, cube_face_images, line, noise, poly, rect, star, stripes, text

GREEN, YELLOW, WHITE, INK = (40, 140, 70), (250, 205, 30), (245, 245, 240), (25, 40, 30)
TL, TW, TH = 0.05, 0.045, 0.065      # tank half-extents
SPOUT0, SPOUT1 = np.array([TL - 0.004, 0.0, 0.03]), np.array([0.136, 0.0, 0.128])
HX = -0.072                          # x of the vertical handle grip


def build() -> ObjectModel:
    """The watering can model (about 0.3 kg, empty), grasped on the tank top between the cap and the handle."""
    d = (SPOUT1 - SPOUT0) / np.linalg.norm(SPOUT1 - SPOUT0)
    rose_c = SPOUT1 + 0.004 * d
    spout = Part.segment("spout", "capsule", 0.0065, SPOUT0, SPOUT1, 0.02, "plastic")
    parts = [
        Part("tank", "box", (TL, TW, TH), (0, 0, TH), 0.21, "tank"),
        Part("filler", "cylinder", (0.018, 0.007), (0.031, 0, 2 * TH + 0.006), 0.012, "cap"),
        spout,
        Part("collar", "cylinder", (0.011, 0.006), tuple((SPOUT0 + 0.004 * d).tolist()), 0.005, "yellow", spout.R),
        Part.segment("rose", "cylinder", 0.016, rose_c - 0.006 * d, rose_c + 0.006 * d, 0.01, "rose"),
        Part.segment("grip", "capsule", 0.0085, (HX, 0, 0.035), (HX, 0, 0.115), 0.02, "yellow"),
        Part.segment("bar_top", "capsule", 0.0075, (-TL + 0.005, 0, 0.115), (HX, 0, 0.115), 0.01, "yellow"),
        Part.segment("bar_low", "capsule", 0.0075, (-TL + 0.005, 0, 0.035), (HX, 0, 0.035), 0.01, "yellow"),
    ]
    materials = [Material("tank", specular=0.3, shininess=0.4, texture="cube"),
                 Material("cap", specular=0.3, texture="wrap"),
                 Material("plastic", (0.16, 0.55, 0.27, 1), specular=0.3),
                 Material("yellow", (0.98, 0.8, 0.12, 1), specular=0.3),
                 Material("rose", specular=0.4, texture="wrap")]
    keypoints = [("nozzle", rose_c + 0.006 * d), ("filler_cap", (0.031, 0, 2 * TH + 0.013)),
                 ("handle_top", (HX, 0, 0.115 + 0.0085)), ("flower_label", (-0.008, TW, 0.075)),
                 ("front_badge", (TL, -0.022, 0.1)), ("scale_top", (0.015, -TW, 0.11))]
    return assemble("watering_can", parts, materials, keypoints, "tank", paint, grasp_xy=(-0.004, 0.0))


def paint(obj: ObjectModel) -> dict:
    """Tank with a flower label, a water scale, a front badge and a fill arrow; cap and rose patterns."""
    tank = obj.part("tank")
    cvs = tank.face_canvases(GREEN)
    for i, cv in enumerate(cvs.values()):
        noise(cv, 21 + i, 0.05)

    def rd(cv, kp):
        return cv.to_rd(tank.local(obj.keypoint(kp)))

    side = cvs["+y"]
    r, d = rd(side, "flower_label")
    rect(side, (r, d + 0.005), (0.08, 0.06), WHITE)
    for k in range(5):  # petals around the keypoint
        a = np.pi / 2 + 2 * np.pi * k / 5
        circle(side, (r + 0.009 * np.cos(a), d - 0.009 * np.sin(a)), 0.006, (220, 60, 120))
    circle(side, (r, d), 0.005, YELLOW)
    line(side, (r, d + 0.014), (r, d + 0.026), GREEN, 0.002)
    text(side, "GARDEN 5L", (r, d + 0.03), 0.006, INK)
    back = cvs["-y"]
    r, d = rd(back, "scale_top")
    rect(back, (r, d + 0.035), (0.006, 0.07), WHITE)
    for k in range(6):
        y = d + 0.012 * k
        line(back, (r - 0.012, y), (r + 0.003, y), INK, 0.0015)
        text(back, f"{5 - k}L" if k < 5 else "", (r + 0.015, y), 0.005, INK)
    star(back, (r, d), 0.006, YELLOW)
    front = cvs["+x"]
    r, d = rd(front, "front_badge")
    circle(front, (r, d), 0.011, YELLOW)
    poly(front, [(r, d - 0.008), (r + 0.007, d + 0.005), (r - 0.007, d + 0.005)], (200, 40, 30))
    text(front, "AQUA", (r + 0.03, d), 0.006, WHITE)
    top = cvs["+z"]
    f = top.to_rd(tank.local(obj.keypoint("filler_cap")))
    poly(top, [(f[0] - 0.028, f[1] - 0.006), (f[0] - 0.021, f[1]), (f[0] - 0.028, f[1] + 0.006)], YELLOW)
    text(top, "FILL", (f[0] - 0.04, f[1]), 0.005, WHITE)
    stripes(top, 0.004, 0.3, (30, 115, 55), angle_deg=45, region=((-0.035, 0.0), (0.045, 0.08)))
    text(cvs["-x"], "RECYCLE", (0, 0.03), 0.006, WHITE)

    cap = obj.part("filler").wrap_canvas(YELLOW)  # the top disc shows the whole image stretched onto it
    stripes(cap, 0.003, 0.3, (210, 170, 20), angle_deg=90)
    h, w = cap.img.shape[:2]
    for frac, col in ((0.8, (150, 115, 10)), (0.62, YELLOW), (0.25, (200, 40, 30))):
        cv2.ellipse(cap.img, (w // 2, h // 2), (int(w / 2 * frac), int(h / 2 * frac)), 0, 0, 360, col, -1, cv2.LINE_AA)
    rose = obj.part("rose").wrap_canvas((230, 230, 225))
    hh, ww = rose.img.shape[:2]
    yy, xx = np.mgrid[0:hh, 0:ww]
    rose.img[((yy % 9) < 3) & ((xx % 9) < 3)] = (40, 40, 40)  # the holes of the rose
    return {"tank": cube_face_images(cvs, 256), "cap": cap.img, "rose": rose.img}
