"""`python -m anyokp learn|detect|stream|eval`: the perception library from the command line."""
from __future__ import annotations

import argparse
import glob
import json
import sys
from pathlib import Path

from .errors import AnyOKPError


def _add_model_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backbone", default=None, help="auto (default for learn), dino_vitb8, dino_vits8, dino_vitb16, dinov2_vitb14, effnet_lite0; detect defaults to the prototypes' backbone")
    p.add_argument("--weights", default=None, help="local checkpoint for a DINO backbone (.safetensors or .pth)")
    p.add_argument("--device", default=None, help="cpu or cuda (default: cuda when present)")
    p.add_argument("--no-binning", action="store_true", help="disable neighbourhood binning (ablation)")
    p.add_argument("--objectness", choices=["on", "off"], default=None, help="objectness attention (default: on for DINO v1 only)")


def _model(args, backbone: str):
    from .pipeline import AnyOKP

    obj = None if args.objectness is None else args.objectness == "on"
    return AnyOKP(backbone=backbone, device=args.device, weights=args.weights, objectness=obj,
                  binning=not args.no_binning, **({"tau_e": args.tau_e} if getattr(args, "tau_e", None) is not None else {}))


def _model_for(args, protos):
    from .pipeline import AnyOKP

    obj = None if args.objectness is None else args.objectness == "on"
    return AnyOKP.for_prototypes(protos, args.backbone, args.device, args.weights, objectness=obj,
                                 binning=False if args.no_binning else None, tau_e=getattr(args, "tau_e", None),
                                 tau_ins=getattr(args, "tau_ins", None))


def cmd_learn(args) -> int:
    """Learn prototypes from a support image and its clicked keypoints; write the .okp file."""
    from .annotations import load_support_keypoints
    from .fileio import check_output_path
    from .imageio import load_rgb

    check_output_path(args.out)
    img = load_rgb(args.image)
    ann = load_support_keypoints(args.keypoints)
    mask = None
    mask_path = args.mask or ann.mask
    if mask_path:
        mask = load_rgb(mask_path)[..., 0] > 127
    okp = _model(args, args.backbone or "auto")
    if args.rotations:
        from .views import parse_rotations

        okp.rotations = parse_rotations(args.rotations)
    protos = okp.learn(img, ann.keypoints, ann.names, mask)
    protos.save(args.out)
    views = f", {protos.n_views} support views" if protos.n_views > 1 else ""
    print(f"learned {protos.n_kp} keypoints ({', '.join(protos.names)}) and {len(protos.edges)} edges with "
          f"{okp.backbone.name}{views} -> {args.out}")
    return 0


def cmd_detect(args) -> int:
    """Detect instances in one image; print a summary, optionally write the detection JSON and a drawing."""
    from .annotations import save_detection
    from .fileio import atomic_write_image, check_output_path
    from .imageio import load_rgb
    from .prototypes import Prototypes

    for out in (args.json, args.viz):
        if out:
            check_output_path(out)
    protos = Prototypes.load(args.prototypes)
    img = load_rgb(args.image)
    okp = _model_for(args, protos)
    det = okp.detect(img, protos)
    print(f"{len(det.instances)} instance(s), {len(det.candidates)} candidates, {det.timings['total'] * 1000:.0f} ms ({okp.backbone.name})")
    for inst in det.instances:
        kps = ", ".join(f"{det.names[k]}=({u:.0f},{v:.0f})" for k, (u, v) in inst.keypoints.items())
        print(f"  #{inst.id} score {inst.score:.3f}: {kps}")
    if args.json:
        save_detection(args.json, det, str(args.image))
    if args.viz:
        from .viz import draw_detection

        atomic_write_image(args.viz, draw_detection(img, det))
    return 0


def cmd_eval(args) -> int:
    """Score detections against ground-truth JSON files (Section IV-A metrics)."""
    from .imageio import load_rgb
    from .metrics import image_metrics, mean_metrics
    from .prototypes import Prototypes

    protos = Prototypes.load(args.prototypes)
    okp = _model_for(args, protos)
    images = sorted(p for p in glob.glob(args.images) if not p.endswith(".json"))
    if not images:
        raise AnyOKPError(f"no images match '{args.images}': give a glob such as 'seq/*.png'")
    rows = []
    for path in images:
        gt_path = Path(path).with_suffix(".json")
        if not gt_path.is_file():
            raise AnyOKPError(f"ground truth '{gt_path}' missing for '{path}': each image needs a JSON beside it")
        gt = load_ground_truth(gt_path)
        img = load_rgb(path)
        det = okp.detect(img, protos)
        rows.append(image_metrics([i.keypoints for i in det.instances], gt, protos.n_kp, img.shape[1]))
    m = mean_metrics(rows)
    print(json.dumps({k: m[k] for k in ("R_KP", "P_KP", "R_INS", "P_INS")} | {"images": len(rows)}, indent=2))
    return 0


def load_ground_truth(path: Path) -> list[dict[int, tuple[float, float]]]:
    """GT instances {k: (u, v)} of visible keypoints from a JSON shaped like the detection JSON (optional 'visible')."""
    data = json.loads(Path(path).read_text())
    return [{int(kp["k"]): (float(kp["u"]), float(kp["v"])) for kp in inst["keypoints"] if kp.get("visible", True)}
            for inst in data["instances"]]


def build_parser() -> argparse.ArgumentParser:
    """The CLI's argument parser (sub-commands learn, detect, stream, eval)."""
    ap = argparse.ArgumentParser(prog="python -m anyokp", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("learn", help="learn prototypes from a support image + keypoint JSON")
    p.add_argument("--image", required=True)
    p.add_argument("--keypoints", required=True, help='JSON {"names": [...], "keypoints": [[u, v], ...]} or a COCO keypoint file')
    p.add_argument("--mask", default=None, help="optional foreground mask PNG (white = object)")
    p.add_argument("--out", required=True, help="the .okp file to write")
    p.add_argument("--rotations", default=None,
                   help="also learn the support turned by these angles (degrees), e.g. 0,-45,45: finds objects "
                        "rotated in the image at one best-prototype search per view and frame (default: 0 only)")
    _add_model_args(p)
    p.set_defaults(func=cmd_learn)
    p = sub.add_parser("detect", help="detect instances and their keypoints in an image")
    p.add_argument("--prototypes", required=True)
    p.add_argument("--image", required=True)
    p.add_argument("--json", default=None, help="write the detection JSON here")
    p.add_argument("--viz", default=None, help="write a drawing (PNG/JPG) here")
    p.add_argument("--tau-e", type=float, default=None, help="edge similarity threshold (default per backbone, +0.05 for prototypes with several support views)")
    p.add_argument("--tau-ins", type=float, default=None, help="instance score threshold: drop weaker sub-graphs (default 0 keeps all; 0.5 measured best for effnet_lite0 in sim)")
    _add_model_args(p)
    p.set_defaults(func=cmd_detect)
    p = sub.add_parser("eval", help="R_KP, P_KP, R_INS, P_INS over images with ground-truth JSON beside them")
    p.add_argument("--prototypes", required=True)
    p.add_argument("--images", required=True, help="glob of query images, each with <name>.json ground truth")
    p.add_argument("--tau-e", type=float, default=None, help="edge similarity threshold (default per backbone, +0.05 for prototypes with several support views)")
    p.add_argument("--tau-ins", type=float, default=None, help="instance score threshold: drop weaker sub-graphs (default 0 keeps all; 0.5 measured best for effnet_lite0 in sim)")
    _add_model_args(p)
    p.set_defaults(func=cmd_eval)
    try:
        from . import stream
    except ImportError:
        stream = None
    if stream is not None and hasattr(stream, "add_arguments"):
        p = sub.add_parser("stream", help="perception on a live camera, video file or URL")
        stream.add_arguments(p)
        p.set_defaults(func=stream.run)
    return ap


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; bad input is one line on stderr and exit code 2."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except AnyOKPError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
