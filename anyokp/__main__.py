"""`python -m anyokp learn|detect|stream|eval|batch|annotate`: the perception library from the command line."""
from __future__ import annotations

import argparse
import glob
import sys
from pathlib import Path

import numpy as np

from .cli_io import add_json_argument, check_json_argument, emit_result, log, progress, run_cli
from .errors import AnyOKPError


#: The --views option's help (detect, eval, stream).
VIEWS_HELP = ("support views searched densely per frame, ranked by a cheap score (anyokp.view_select; default "
              "8); 'all' searches every view (the full search, the reference)")


def _add_model_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backbone", default=None, help="auto (default for learn), dino_vitb8, dino_vits8, dino_vitb16, dinov2_vitb14, effnet_lite0 (effnet_lite1, effnet_lite2 with their packages); detect defaults to the prototypes' backbone")
    p.add_argument("--weights", default=None, help="local checkpoint for a DINO backbone (.safetensors or .pth)")
    p.add_argument("--device", default=None, help="cpu or cuda (default: cuda when present)")
    p.add_argument("--runtime", default=None, choices=["auto", "torch", "onnxruntime", "openvino"],
                   help="who runs the backbone (default auto: the fastest installed on CPU, torch on CUDA)")
    p.add_argument("--no-binning", action="store_true", help="disable neighbourhood binning (ablation)")
    p.add_argument("--objectness", choices=["on", "off"], default=None, help="objectness attention (default: on for DINO v1 only)")


def _model(args, backbone: str):
    from .pipeline import AnyOKP

    obj = None if args.objectness is None else args.objectness == "on"
    return AnyOKP(backbone=backbone, device=args.device, weights=args.weights, objectness=obj,
                  binning=not args.no_binning, runtime=args.runtime, **({"tau_e": args.tau_e} if getattr(args, "tau_e", None) is not None else {}))


def _model_for(args, protos):
    from .pipeline import AnyOKP

    obj = None if args.objectness is None else args.objectness == "on"
    return AnyOKP.for_prototypes(protos, args.backbone, args.device, args.weights, objectness=obj,
                                 binning=False if args.no_binning else None, tau_e=getattr(args, "tau_e", None),
                                 tau_ins=getattr(args, "tau_ins", None), runtime=args.runtime,
                                 views=getattr(args, "views", None))


def cmd_learn(args) -> int:
    """Learn prototypes from one or more support images and their clicked keypoints; write the .okp file."""
    from .annotations import load_support_keypoints
    from .fileio import check_output_path
    from .imageio import load_rgb
    from .prototypes import Prototypes
    from .views import SupportView

    check_output_path(args.out)
    check_json_argument(args)
    images, kfiles = args.image or [], args.keypoints or []
    if len(images) != len(kfiles):
        raise AnyOKPError(f"{len(images)} --image and {len(kfiles)} --keypoints given: give one --keypoints JSON "
                          "after each --image")
    if not images:
        raise AnyOKPError("no support image: give --image IMG --keypoints JSON (repeat the pair for more views)")
    if args.mask and len(images) > 1:
        raise AnyOKPError("--mask applies to one image: with several views name each mask in its keypoint JSON")
    base = Prototypes.load(args.add_view) if args.add_view else None
    views = []
    for img_path, kp_path in zip(images, kfiles):
        ann = load_support_keypoints(kp_path)
        img = load_rgb(img_path)
        mask_path = args.mask or ann.mask
        mask = load_rgb(mask_path)[..., 0] > 127 if mask_path else None
        views.append(SupportView(img, ann.keypoints, ann.names, mask, unlabelled=ann.unlabelled))
    okp = _model_for(args, base) if base is not None else _model(args, args.backbone or "auto")
    if base is not None:  # new views are learned as the others were, unless told otherwise
        from .views import normalise_rotations, normalise_scales

        okp.rotations, okp.scales = normalise_rotations(base.rotations), normalise_scales(base.scales)
    if args.rotations:
        from .views import parse_rotations

        okp.rotations = parse_rotations(args.rotations)
    if args.scales:
        from .views import parse_scales

        okp.scales = parse_scales(args.scales)
    if base is not None:
        protos = okp.add_views(base, views)
    elif len(views) == 1 and not len(views[0].unlabelled):
        protos = okp.learn(views[0].rgb, views[0].keypoints, views[0].names, views[0].mask)
    else:
        protos = okp.learn_views(views)
    protos.save(args.out)
    views = f", {protos.n_views} support views" if protos.n_views > 1 else ""
    log(f"learned {protos.n_kp} keypoints ({', '.join(protos.names)}) and {len(protos.edges)} edges with "
        f"{okp.backbone.name}{views} -> {args.out}")
    emit_result({"prototypes": str(args.out), "backbone": okp.backbone.name, "names": list(protos.names),
                 "keypoints": int(protos.n_kp), "edges": int(len(protos.edges)), "views": int(protos.n_views),
                 "rotations": protos.rotations, "scales": protos.scales}, args.json)
    return 0


def cmd_detect(args) -> int:
    """Detect instances in one image: the detection JSON on stdout (and in --json), a summary on stderr, a drawing."""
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
    log(f"{len(det.instances)} instance(s), {len(det.candidates)} candidates, {det.timings['total'] * 1000:.0f} ms ({okp.backbone.name})")
    for inst in det.instances:
        kps = ", ".join(f"{det.names[k]}=({u:.0f},{v:.0f})" for k, (u, v) in inst.keypoints.items())
        log(f"  #{inst.id} score {inst.score:.3f}: {kps}")
    if args.viz:
        from .viz import draw_detection

        atomic_write_image(args.viz, draw_detection(img, det))
    if args.json:
        save_detection(args.json, det, str(args.image))
    emit_result(det.to_json(str(args.image)))
    return 0


def cmd_eval(args) -> int:
    """Score detections against ground-truth JSON files (Section IV-A metrics)."""
    from .imageio import load_rgb
    from .metrics import image_metrics, mean_metrics
    from .prototypes import Prototypes

    check_json_argument(args)
    protos = Prototypes.load(args.prototypes)
    okp = _model_for(args, protos)
    images = sorted(p for p in glob.glob(args.images) if not p.endswith(".json"))
    if not images:
        raise AnyOKPError(f"no images match '{args.images}': give a glob such as 'seq/*.png'")
    rows = []
    gts = []
    for path in images:  # every ground-truth file is checked before the first (slow) detection
        gt_path = Path(path).with_suffix(".json")
        if not gt_path.is_file():
            raise AnyOKPError(f"ground truth '{gt_path}' missing for '{path}': each image needs a JSON beside it")
        gts.append(load_ground_truth(gt_path, protos.n_kp))
    for path, gt in zip(progress(images, desc="eval", unit="image"), gts):
        img = load_rgb(path)
        det = okp.detect(img, protos)
        rows.append(image_metrics([i.keypoints for i in det.instances], gt, protos.n_kp, img.shape[1]))
    m = mean_metrics(rows)
    emit_result({k: m[k] for k in ("R_KP", "P_KP", "R_INS", "P_INS")} | {"images": len(rows)}, args.json)
    return 0


def load_ground_truth(path: Path, n_kp: int | None = None) -> list[dict[int, tuple[float, float]]]:
    """GT instances {k: (u, v)} of visible keypoints from a JSON shaped like the detection JSON (optional 'visible');
    a malformed file is one AnyOKPError naming what is wrong."""
    from .annotations import read_json

    data = read_json(path, "ground-truth file")
    bad = f"ground-truth file '{path}'"
    if not isinstance(data.get("instances"), list):
        raise AnyOKPError(f"{bad} has no 'instances' list: expected the detection JSON's shape")
    out = []
    for i, inst in enumerate(data["instances"]):
        kps = inst.get("keypoints") if isinstance(inst, dict) else None
        if not isinstance(kps, list):
            raise AnyOKPError(f"{bad}: instance {i} needs a 'keypoints' list of {{k, u, v}}")
        got = {}
        for kp in kps:
            try:
                k, u, v = int(kp["k"]), float(kp["u"]), float(kp["v"])
                visible = kp.get("visible", True)
            except (KeyError, TypeError, ValueError, OverflowError, AttributeError):
                raise AnyOKPError(f"{bad}: instance {i} has a keypoint that is not {{k, u, v}} numbers") from None
            if not (np.isfinite(u) and np.isfinite(v)) or k < 0 or (n_kp is not None and k >= n_kp):
                raise AnyOKPError(f"{bad}: instance {i} has keypoint k={k} at ({u}, {v}): k must name one of the "
                                  f"{n_kp if n_kp is not None else 'known'} keypoints and u, v be finite pixels")
            if visible is not False:
                got[k] = (u, v)
        out.append(got)
    return out


def build_parser() -> argparse.ArgumentParser:
    """The CLI's argument parser (sub-commands learn, detect, eval, stream, batch, annotate)."""
    ap = argparse.ArgumentParser(prog="python -m anyokp", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("learn", help="learn prototypes from a support image + keypoint JSON")
    p.add_argument("--image", action="append", help="a support image; repeat --image/--keypoints for more views of "
                                                     "the object (keypoints by name, hidden ones left out)")
    p.add_argument("--keypoints", action="append", help='JSON {"names": [...], "keypoints": [[u, v], ...]} or a COCO '
                                                         'keypoint file, one after each --image')
    p.add_argument("--mask", default=None, help="optional foreground mask PNG (white = object), one image only")
    p.add_argument("--add-view", default=None, metavar="OKP",
                   help="extend these prototypes with the given views (its backbone, settings, rotations and scales "
                        "unless --rotations/--scales say otherwise; --out may be the same file, replaced atomically)")
    p.add_argument("--out", required=True, help="the .okp file to write")
    add_json_argument(p, "the learned summary")
    p.add_argument("--rotations", default=None,
                   help="also learn the support turned by these angles (degrees), e.g. 0,-45,45: finds objects "
                        "rotated in the image at one best-prototype search per view and frame (default: 0 only)")
    p.add_argument("--scales", default=None,
                   help="also learn the support scaled by these factors, e.g. 1,0.75: finds objects seen from farther "
                        "away than the support, at one best-prototype search per copy and frame (default: 1 only)")
    _add_model_args(p)
    p.set_defaults(func=cmd_learn)
    p = sub.add_parser("detect", help="detect instances and their keypoints in an image")
    p.add_argument("--prototypes", required=True)
    p.add_argument("--image", required=True)
    p.add_argument("--json", default=None, help="also write the detection JSON (printed on stdout) here")
    p.add_argument("--views", default=None, metavar="K|all", help=VIEWS_HELP)
    p.add_argument("--viz", default=None, help="write a drawing (PNG/JPG) here")
    p.add_argument("--tau-e", type=float, default=None, help="edge similarity threshold (default per backbone, +0.05 for prototypes with several support views)")
    p.add_argument("--tau-ins", type=float, default=None, help="instance score threshold: drop weaker sub-graphs (default 0 keeps all; 0.5 measured best for effnet_lite0 in sim)")
    _add_model_args(p)
    p.set_defaults(func=cmd_detect)
    p = sub.add_parser("eval", help="R_KP, P_KP, R_INS, P_INS over images with ground-truth JSON beside them")
    p.add_argument("--prototypes", required=True)
    p.add_argument("--images", required=True, help="glob of query images, each with <name>.json ground truth")
    p.add_argument("--views", default=None, metavar="K|all", help=VIEWS_HELP)
    add_json_argument(p, "the metrics")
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
    from . import batch

    p = sub.add_parser("batch", help="label a whole image set (Ray Data, local or a cluster): JSON lines + COCO keypoints")
    batch.add_arguments(p)
    p.set_defaults(func=batch.run)
    from . import annotate

    p = sub.add_parser("annotate", help="click support keypoints (and a mask) in a local web page; writes support.json")
    annotate.add_arguments(p)
    p.set_defaults(func=annotate.run)
    return ap


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; bad input is one line on stderr and exit code 2."""
    args = build_parser().parse_args(argv)
    return run_cli(lambda: args.func(args))


if __name__ == "__main__":
    sys.exit(main())
