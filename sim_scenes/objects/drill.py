"""A cordless drill standing on its battery: orange housing, black grip, red trigger, a flat vent plate on top."""
from __future__ import annotations

from .model import Material, ObjectModel, Part, assemble, rot
from .skins import circle, cube_face_images, noise, rect, star, stripes, text

ORANGE, BLACK, GREY = (235, 120, 20), (28, 28, 30), (70, 72, 76)
AXIS_Z = 0.185        # height of the motor/chuck axis
MOTOR_R, MOTOR_HL = 0.03, 0.065


def build() -> ObjectModel:
    """The drill model (about 0.36 kg), grasped on the vent plate above the grip."""
    along_x = rot("y", 90)
    parts = [
        Part("battery", "box", (0.045, 0.038, 0.025), (0, 0, 0.025), 0.17, "battery"),
        Part("foot", "box", (0.04, 0.03, 0.008), (0, 0, 0.058), 0.02, "grip"),
        Part("grip", "box", (0.018, 0.016, 0.047), (-0.015, 0, 0.113), 0.04, "grip"),
        Part("trigger", "box", (0.006, 0.008, 0.012), (0.009, 0, 0.145), 0.005, "trigger"),
        Part("motor", "cylinder", (MOTOR_R, MOTOR_HL), (0, 0, AXIS_Z), 0.06, "housing", along_x),
        Part("rear_cap", "cylinder", (MOTOR_R + 0.001, 0.005), (-MOTOR_HL, 0, AXIS_Z), 0.008, "steel", along_x),
        Part("collar", "cylinder", (MOTOR_R + 0.001, 0.005), (MOTOR_HL, 0, AXIS_Z), 0.008, "rubber", along_x),
        Part("chuck", "cylinder", (0.017, 0.018), (0.088, 0, AXIS_Z), 0.025, "chuck", along_x),
        Part("nose", "cylinder", (0.009, 0.007), (0.113, 0, AXIS_Z), 0.005, "steel", along_x),
        Part("bit", "cylinder", (0.003, 0.018), (0.138, 0, AXIS_Z), 0.004, "steel", along_x),
        Part("vent_plate", "box", (0.03, 0.024, 0.004), (0.0, 0, AXIS_Z + MOTOR_R - 0.002), 0.01, "plate"),
    ]
    materials = [Material("battery", specular=0.2, texture="cube"), Material("grip", specular=0.1, texture="cube"),
                 Material("trigger", (0.8, 0.1, 0.08, 1), specular=0.4),
                 Material("housing", specular=0.5, shininess=0.5, texture="wrap"),
                 Material("steel", (0.72, 0.73, 0.75, 1), specular=0.8, shininess=0.8),
                 Material("rubber", (0.1, 0.1, 0.11, 1), specular=0.1),
                 Material("chuck", specular=0.4, texture="wrap"), Material("plate", specular=0.3, texture="cube")]
    top = AXIS_Z + MOTOR_R + 0.002
    keypoints = [("chuck_tip", (0.156, 0, AXIS_Z)), ("trigger", (0.015, 0, 0.145)),
                 ("battery_front", (0.045, 0.012, 0.03)), ("battery_back", (-0.045, -0.01, 0.032)),
                 ("top_vent", (0.019, 0.009, top)), ("side_logo", (-0.045, MOTOR_R * 0.7071, AXIS_Z + MOTOR_R * 0.7071))]
    return assemble("drill", parts, materials, keypoints, "vent_plate", paint)


def paint(obj: ObjectModel) -> dict:
    """Battery label and LEDs, ribbed grip, vented plate with a logo, housing with a brand band, ribbed chuck."""
    def rd(cv, part, kp):
        return cv.to_rd(obj.part(part).local(obj.keypoint(kp)))

    bat = obj.part("battery").face_canvases(BLACK)
    front = bat["+x"]
    r, d = rd(front, "battery", "battery_front")
    rect(front, (0, 0.004), (0.07, 0.03), (250, 200, 30))
    text(front, "18V", (r - 0.03, d), 0.01, BLACK)
    circle(front, (r, d), 0.006, (40, 200, 60))
    circle(front, (r, d), 0.0025, (230, 255, 230))
    for k in range(3):
        rect(front, (r + 0.008 + 0.005 * k, d + 0.012), (0.003, 0.003), (40, 200, 60))
    back = bat["-x"]
    r, d = rd(back, "battery", "battery_back")
    rect(back, (r, d), (0.024, 0.012), (220, 30, 30))
    text(back, "PUSH", (r, d), 0.005, (255, 255, 255))
    for f in ("+y", "-y"):
        rect(bat[f], (0, 0.005), (0.09, 0.012), ORANGE)
        text(bat[f], "LI-ION 4.0Ah" if f == "+y" else "ANYOKP", (0, 0.005), 0.007, BLACK)
    for cv in bat.values():
        noise(cv, 3, 0.08)

    grip = obj.part("grip").face_canvases(BLACK)
    for f in ("+y", "-y", "-x"):
        stripes(grip[f], 0.006, 0.45, (60, 62, 66), angle_deg=90)
    rect(grip["+x"], (0, 0.01), (0.02, 0.05), (60, 62, 66))
    circle(grip["+y"], (0, -0.02), 0.007, ORANGE)
    text(grip["-y"], "2", (0, -0.02), 0.01, ORANGE)

    plate = obj.part("vent_plate").face_canvases(GREY)
    top = plate["+z"]
    for k in range(6):
        rect(top, (-0.02 + 0.005 * k, 0.0), (0.0022, 0.036), (25, 25, 28))
    r, d = rd(top, "vent_plate", "top_vent")
    circle(top, (r, d), 0.008, ORANGE)
    star(top, (r, d), 0.0065, BLACK)

    motor = obj.part("motor")
    housing = motor.wrap_canvas(ORANGE)
    noise(housing, 5, 0.05)
    r, d = rd(housing, "motor", "side_logo")
    rect(housing, (r, 0.0), (0.028, 2 * MOTOR_HL), BLACK)   # a black band on the +y side, along the housing
    circle(housing, (r, d), 0.008, ORANGE)
    text(housing, "AK", (r, d), 0.006, BLACK)
    text(housing, "TURBO 18", (r, d - 0.03), 0.007, (255, 255, 255), rotate=3)
    r2, _ = housing.rd_at(270, 0)
    for k in range(5):  # vent slots on the -y side
        rect(housing, (r2, -0.045 + 0.006 * k), (0.02, 0.0025), BLACK)
    text(housing, "DRILL", (r2, 0.02), 0.008, BLACK, rotate=1)

    chuck = obj.part("chuck").wrap_canvas((40, 40, 44))
    stripes(chuck, 0.005, 0.4, (110, 110, 115))
    rect(chuck, (0, -0.014), (chuck.width_m, 0.006), (180, 180, 185))
    return {"battery": cube_face_images(bat, 256), "grip": cube_face_images(grip, 256),
            "housing": housing.img, "chuck": chuck.img, "plate": cube_face_images(plate, 128)}
