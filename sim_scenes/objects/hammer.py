"""A claw hammer lying on its side: steel head with a round striking face and a split claw, wooden handle, rubber grip."""
from __future__ import annotations

import numpy as np

from .model import Material, ObjectModel, Part, assemble, rot
from .skins import circle, cube_face_images, noise, poly, rect, star, stripes, text

STEEL, WOOD, BLACK, YELLOW = (70, 74, 82), (196, 150, 95), (30, 30, 32), (250, 200, 20)
HX, HXH, HYH, HZH = 0.082, 0.028, 0.06, 0.02   # head centre x and half-extents
CLAW_TILT = -25.0                                 # the claw curves up, away from the table


def build() -> ObjectModel:
    """The hammer model (about 0.36 kg), grasped on the head's upward side face, next to the handle."""
    claw_R = rot("x", CLAW_TILT)
    claw_c = np.array([HX, -HYH - 0.019, HZH + 0.009])
    claw = Part("claw", "box", (0.017, 0.022, 0.005), tuple(claw_c.tolist()), 0.02, "claw", claw_R)
    parts = [
        Part("head", "box", (HXH, HYH, HZH), (HX, 0, HZH), 0.26, "head"),
        Part("face", "cylinder", (0.016, 0.008), (HX, HYH + 0.007, HZH), 0.02, "face", rot("x", -90)),
        claw,
        Part("handle", "box", (0.06, 0.013, 0.011), (0.005, 0, HZH), 0.02, "wood"),
        Part("grip", "box", (0.04, 0.016, 0.018), (-0.09, 0, 0.018), 0.03, "grip"),
        Part("butt", "box", (0.004, 0.017, 0.019), (-0.134, 0, 0.019), 0.004, "butt"),
    ]
    materials = [Material("head", specular=0.7, shininess=0.7, texture="cube"),
                 Material("face", (0.82, 0.83, 0.85, 1), specular=0.9, shininess=0.9),
                 Material("claw", specular=0.7, shininess=0.7, texture="cube"),
                 Material("wood", specular=0.2, texture="cube"), Material("grip", specular=0.1, texture="cube"),
                 Material("butt", (0.98, 0.78, 0.1, 1), specular=0.3)]
    keypoints = [("claw_tip", claw.world((0.0, -0.022, 0.005))), ("face", (HX, HYH + 0.015, HZH)),
                 ("head_logo", (HX + 0.006, 0.032, 2 * HZH)), ("grip_top", (-0.055, 0.006, 0.036)),
                 ("handle_end", (-0.121, -0.007, 0.036))]
    # another hammer laid across the grip (its own grip crossing there) rests on it and on its own head, leaning
    return assemble("hammer", parts, materials, keypoints, "head", paint, crossing_x=-0.07)


def paint(obj: ObjectModel) -> dict:
    """Dark steel head with a brand and weight mark, notched claw, wood-grain handle, ribbed grip with a yellow band."""
    def rd(cv, part, kp):
        return cv.to_rd(obj.part(part).local(obj.keypoint(kp)))

    head = obj.part("head").face_canvases(STEEL)
    for i, cv in enumerate(head.values()):
        noise(cv, 41 + i, 0.06, cell=0.002)
    top = head["+z"]
    r, d = rd(top, "head", "head_logo")
    circle(top, (r, d), 0.008, YELLOW)
    star(top, (r, d), 0.0065, BLACK)
    text(top, "500g", (r - 0.002, d + 0.03), 0.006, (200, 200, 205), rotate=1)
    text(top, "FORGED", (r - 0.002, d + 0.07), 0.005, (200, 200, 205), rotate=1)
    claw = obj.part("claw").face_canvases(STEEL)
    ct = claw["+z"]
    poly(ct, [(-0.003, -0.022), (0.003, -0.022), (0.0, 0.008)], (15, 15, 18))  # the nail slot
    rect(ct, (0.0, 0.018), (0.034, 0.004), (120, 125, 130))
    wood = obj.part("handle").face_canvases(WOOD)
    for i, cv in enumerate(wood.values()):
        stripes(cv, 0.003, 0.3, (170, 120, 70), angle_deg=2)
        noise(cv, 51 + i, 0.08, cell=0.003)
    grip = obj.part("grip").face_canvases(BLACK)
    gt = grip["+z"]
    stripes(gt, 0.005, 0.45, (60, 60, 64), angle_deg=0)
    r, d = rd(gt, "grip", "grip_top")
    rect(gt, (r - 0.004, 0.0), (0.008, 0.032), YELLOW)
    circle(gt, (r, d), 0.003, BLACK)
    r, d = rd(gt, "grip", "handle_end")
    rect(gt, (r, d), (0.012, 0.01), (200, 40, 30))
    text(gt, "GRIP", (r, d), 0.004, (255, 255, 255))
    for f in ("+y", "-y"):
        stripes(grip[f], 0.005, 0.45, (60, 60, 64), angle_deg=90)
    return {"head": cube_face_images(head, 256), "claw": cube_face_images(claw, 128),
            "wood": cube_face_images(wood, 256), "grip": cube_face_images(grip, 256)}
