"""A small red fire extinguisher standing on its foot ring: printed label, valve head, gauge, lever plate, hose."""
from __future__ import annotations

import cv2
import numpy as np

from .model import Material, ObjectModel, Part, assemble, rot
from .skins import circle, cube_face_images, line, poly, rect, stripes, text, warning_triangle

RED, WHITE, BLACK, BRASS = (200, 25, 25), (245, 245, 240), (25, 25, 25), (190, 150, 60)
R, BODY_TOP = 0.045, 0.165
HEAD_Z = 0.205
LEVER_Z = HEAD_Z + 0.012 + 0.003
HOSE_X = R + 0.008


def build() -> ObjectModel:
    """The extinguisher model (about 0.45 kg), grasped on the lever plate on top of the valve head."""
    parts = [
        Part("body", "cylinder", (R, BODY_TOP / 2), (0, 0, BODY_TOP / 2), 0.3, "body"),
        Part("foot", "cylinder", (R + 0.001, 0.006), (0, 0, 0.006), 0.02, "black"),
        Part("dome", "ellipsoid", (R, R, 0.022), (0, 0, BODY_TOP), 0.04, "red"),
        Part("neck", "cylinder", (0.012, 0.012), (0, 0, BODY_TOP + 0.026), 0.01, "brass"),
        Part("head", "box", (0.022, 0.014, 0.012), (0, 0, HEAD_Z), 0.03, "head"),
        Part("lever", "box", (0.034, 0.022, 0.003), (-0.008, 0, LEVER_Z), 0.01, "lever"),
        Part("gauge", "cylinder", (0.009, 0.006), (-0.004, -0.02, HEAD_Z), 0.004, "gauge", rot("x", 90)),
        Part.segment("hose_a", "capsule", 0.006, (0.02, 0, HEAD_Z - 0.004), (HOSE_X, 0, BODY_TOP), 0.01, "black"),
        Part.segment("hose_b", "capsule", 0.006, (HOSE_X, 0, BODY_TOP), (HOSE_X, 0, 0.075), 0.015, "black"),
        Part("clamp", "cylinder", (0.0078, 0.004), (HOSE_X, 0, BODY_TOP - 0.006), 0.002, "yellow"),
        Part("nozzle", "cylinder", (0.009, 0.014), (HOSE_X, 0, 0.062), 0.01, "nozzle"),
    ]
    materials = [Material("body", specular=0.6, shininess=0.6, texture="wrap"),
                 Material("red", (0.78, 0.1, 0.1, 1), specular=0.6, shininess=0.6),
                 Material("black", (0.1, 0.1, 0.1, 1), specular=0.2),
                 Material("yellow", (0.98, 0.78, 0.08, 1), specular=0.4),
                 Material("brass", (0.75, 0.6, 0.25, 1), specular=0.8, shininess=0.7),
                 Material("head", specular=0.6, texture="cube"), Material("lever", specular=0.5, texture="cube"),
                 Material("gauge", specular=0.5, texture="wrap"), Material("nozzle", specular=0.3, texture="wrap")]
    a = np.deg2rad(200.0)
    keypoints = [("nozzle", (HOSE_X + 0.009, 0, 0.062)), ("gauge", (-0.004, -0.026, HEAD_Z)),
                 ("lever_tip", (-0.034, 0.01, LEVER_Z + 0.003)), ("lever_back", (0.02, -0.011, LEVER_Z + 0.003)),
                 ("hose_bend", (HOSE_X, 0, BODY_TOP + 0.006)), ("pictogram", (-R, 0, 0.105)),
                 ("class_badge", (R * np.cos(a), R * np.sin(a), 0.045))]
    return assemble("extinguisher", parts, materials, keypoints, "lever", paint)


def paint(obj: ObjectModel) -> dict:
    """Label with flame pictogram and class badge, valve head, a lever with a grip, a gauge dial, a ringed nozzle."""
    body = obj.part("body")
    lab = body.wrap_canvas(RED)

    def rd(cv, part, kp):
        return cv.to_rd(obj.part(part).local(obj.keypoint(kp)))

    r, d = rd(lab, "body", "pictogram")
    rect(lab, (r, d + 0.015), (0.09, 0.11), WHITE)
    text(lab, "FIRE", (r, d - 0.03), 0.008, RED)
    text(lab, "EXTINGUISHER", (r, d - 0.018), 0.0045, RED)
    rect(lab, (r, d), (0.022, 0.022), RED)
    poly(lab, [(r, d - 0.009), (r + 0.007, d + 0.004), (r + 0.003, d + 0.008), (r - 0.004, d + 0.008),
               (r - 0.007, d + 0.003)], WHITE)  # a flame
    circle(lab, (r, d + 0.004), 0.003, RED)
    for k in range(3):
        line(lab, (r - 0.035, d + 0.022 + 0.007 * k), (r + 0.035, d + 0.022 + 0.007 * k), (120, 120, 120), 0.0012)
    rb, db = rd(lab, "body", "class_badge")
    rect(lab, (rb, db), (0.03, 0.014), (30, 70, 170))
    text(lab, "ABC", (rb, db), 0.007, WHITE)
    warning_triangle(lab, lab.rd_at(90, -0.04), 0.02)
    text(lab, "2 kg", lab.rd_at(300, 0.01), 0.009, WHITE)
    stripes(lab, 0.01, 0.5, (170, 20, 20), angle_deg=0, region=(lab.rd_at(180, BODY_TOP / 2 - 0.006), (0.3, 0.008)))

    head = obj.part("head").face_canvases(BLACK)
    for f in ("+y", "-y"):
        text(head[f], "CO2", (0, 0), 0.006, WHITE)
    lever = obj.part("lever").face_canvases((40, 40, 45))
    top = lever["+z"]
    stripes(top, 0.004, 0.4, (90, 90, 95), angle_deg=90, region=((0.012, 0), (0.04, 0.04)))
    r, d = rd(top, "lever", "lever_tip")
    circle(top, (r, d), 0.005, (250, 200, 20))
    text(top, "PULL", (r + 0.012, -d), 0.0045, (250, 200, 20), rotate=1)
    r, d = rd(top, "lever", "lever_back")
    rect(top, (r, d), (0.008, 0.008), (40, 110, 220))
    rect(top, (r, d), (0.003, 0.003), WHITE)

    gauge = obj.part("gauge").wrap_canvas(WHITE)  # the outer disc shows the whole image, turned half a turn
    g = gauge.img
    h, w = g.shape[:2]
    cv2.ellipse(g, (w // 2, h // 2), (int(w * 0.4), int(h * 0.4)), 0, 200, 340, (40, 170, 40), max(1, h // 12))
    cv2.ellipse(g, (w // 2, h // 2), (int(w * 0.4), int(h * 0.4)), 0, 150, 200, RED, max(1, h // 12))
    cv2.line(g, (w // 2, h // 2), (int(w * 0.7), int(h * 0.3)), BLACK, max(1, h // 20), cv2.LINE_AA)
    gauge.img = np.ascontiguousarray(np.rot90(g, 2))
    noz = obj.part("nozzle").wrap_canvas(BLACK)
    stripes(noz, 0.006, 0.35, (250, 200, 20), angle_deg=90)
    return {"body": lab.img, "head": cube_face_images(head, 128), "lever": cube_face_images(lever, 128),
            "gauge": gauge.img, "nozzle": noz.img}
