"""A taped kraft-paper shipping box: a different print at each top corner, product label on one long side."""
from __future__ import annotations

import numpy as np

from .model import Material, ObjectModel, Part, assemble
from .skins import barcode, circle, cube_face_images, line, noise, poly, rect, star, stripes, text, warning_triangle

L, W, H = 0.16, 0.11, 0.075          # carton extents (x, y, z)
TAPE_W, TAPE_T = 0.046, 0.0015       # packing tape width and thickness
INSET = 0.008                        # corner keypoints sit this far inside the top corners
KRAFT, INK = (196, 152, 102), (40, 30, 25)


def build() -> ObjectModel:
    """The paper box model (0.3 kg), grasped on the tape at the centre of its top."""
    parts = [
        Part("carton", "box", (L / 2, W / 2, H / 2), (0, 0, H / 2), 0.27, "carton"),
        Part("tape_top", "box", (L / 2, TAPE_W / 2, TAPE_T / 2), (0, 0, H + TAPE_T / 2), 0.01, "tape"),
        Part("tape_front", "box", (TAPE_T / 2, TAPE_W / 2, 0.016), (L / 2 + TAPE_T / 2, 0, H - 0.016), 0.01, "tape"),
        Part("tape_back", "box", (TAPE_T / 2, TAPE_W / 2, 0.016), (-L / 2 - TAPE_T / 2, 0, H - 0.016), 0.01, "tape"),
    ]
    materials = [Material("carton", specular=0.05, shininess=0.1, texture="cube"),
                 Material("tape", specular=0.5, shininess=0.6, texture="cube")]
    cx, cy = L / 2 - INSET, W / 2 - INSET
    keypoints = [("corner_logo", (cx, cy, H)), ("corner_barcode", (cx, -cy, H)),
                 ("corner_arrows", (-cx, cy, H)), ("corner_fragile", (-cx, -cy, H)),
                 ("side_logo", (0.035, W / 2, 0.035))]
    return assemble("paper_box", parts, materials, keypoints, "tape_top", paint)


def paint(obj: ObjectModel) -> dict:
    """Kraft faces with corner marks, handling symbols and a product label; printed tape."""
    carton = obj.part("carton")
    cvs = carton.face_canvases(KRAFT)
    for i, cv in enumerate(cvs.values()):
        noise(cv, 11 + i, 0.07)
    top = cvs["+z"]

    def at(cv, name):
        return cv.to_rd(carton.local(obj.keypoint(name)))

    colours = {"corner_logo": (200, 30, 30), "corner_barcode": (20, 20, 20), "corner_arrows": (30, 70, 170),
               "corner_fragile": (20, 120, 50)}
    for name, col in colours.items():  # an L-bracket whose vertex is the keypoint, opening toward the box centre
        r, d = at(top, name)
        sr, sd = -np.sign(r), -np.sign(d)
        poly(top, [(r, d), (r + sr * 0.03, d), (r + sr * 0.03, d + sd * 0.006), (r + sr * 0.006, d + sd * 0.006),
                   (r + sr * 0.006, d + sd * 0.024), (r, d + sd * 0.024)], col)
        circle(top, (r, d), 0.0025, (245, 240, 230))
    r, d = at(top, "corner_logo")
    star(top, (r - 0.022, d + 0.02), 0.011, (200, 30, 30))
    r, d = at(top, "corner_barcode")
    rect(top, (r - 0.03, d - 0.017), (0.04, 0.02), (245, 240, 230))
    barcode(top, (r - 0.03, d - 0.017), (0.034, 0.014), "paper_box")
    r, d = at(top, "corner_arrows")
    for k in (0, 1):
        x = r + 0.016 + k * 0.013
        poly(top, [(x, d + 0.012), (x - 0.005, d + 0.02), (x + 0.005, d + 0.02)], (30, 70, 170))
        rect(top, (x, d + 0.029), (0.0035, 0.018), (30, 70, 170))
    r, d = at(top, "corner_fragile")
    poly(top, [(r + 0.015, d - 0.036), (r + 0.031, d - 0.036), (r + 0.027, d - 0.022), (r + 0.019, d - 0.022)],
         (20, 120, 50))  # a wine glass: bowl, stem, foot
    rect(top, (r + 0.023, d - 0.016), (0.0025, 0.012), (20, 120, 50))
    rect(top, (r + 0.023, d - 0.0105), (0.012, 0.0025), (20, 120, 50))
    text(top, "FRAGILE", (r + 0.062, d - 0.007), 0.007, (20, 120, 50))
    text(top, "THIS SIDE UP", (-0.035, -0.035), 0.006, INK)
    text(top, "No. 42", (0.02, 0.038), 0.006, INK)

    side = cvs["+y"]  # product label with its logo at the side keypoint
    r, d = at(side, "side_logo")
    rect(side, (r - 0.015, d), (0.11, 0.05), (250, 248, 240))
    rect(side, (r - 0.015, d), (0.11, 0.05), (200, 30, 30), thickness=0.002)
    circle(side, (r, d), 0.013, (200, 30, 30))
    star(side, (r, d), 0.010, (250, 248, 240))
    text(side, "ANYOKP", (r - 0.042, d - 0.01), 0.009, (200, 30, 30))
    text(side, "PARTS", (r - 0.042, d + 0.006), 0.007, INK)
    barcode(side, (r - 0.042, d + 0.018), (0.03, 0.006), "side")
    back = cvs["-y"]
    warning_triangle(back, (-0.04, -0.005), 0.03)
    text(back, "KEEP DRY", (0.03, -0.012), 0.008, INK)
    for k in range(3):  # umbrella drops
        circle(back, (0.015 + 0.012 * k, 0.012), 0.003, (30, 70, 170))
    for f, label in (("+x", "A-17"), ("-x", "B-03")):
        text(cvs[f], label, (0.0, 0.02), 0.012, INK)
    line(cvs["-z"], (-L / 2, 0), (L / 2, 0), (150, 110, 70), 0.002)

    tape = {f: c for f, c in obj.part("tape_top").face_canvases((214, 178, 120)).items()}
    stripes(tape["+z"], 0.004, 0.08, (190, 150, 95), angle_deg=90)
    for x in (-0.055, 0.0, 0.055):
        text(tape["+z"], "PACKED", (x, 0.0), 0.008, (150, 40, 30))
    return {"carton": cube_face_images(cvs, 512), "tape": cube_face_images(tape, 256)}
