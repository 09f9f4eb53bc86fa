"""``peng-geo train-crossview``: train (or evaluate) the stage-1 cross-view encoders of the ``crossview`` back end."""
from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

from peng_geo.cliutil import float_type, input_file, input_folder, int_type, output_folder
from peng_geo.errors import UsageError
from peng_geo.fileio import add_allow_outside_paths_flag

_ARCHS = ("convnext_tiny", "convnext_nano", "convnext_pico", "convnext_femto", "convnext_atto", "cpu_small")
#: The largest --image-size: a 1024 px satellite tile and 1024 x 768 street view per sample are already far beyond
#: the paper's 384 px; larger sizes only exhaust the memory (--image-size 100000 asked for a 800000 px panorama).
MAX_IMAGE_SIZE = 1024
_DEVICE = re.compile(r"(auto|cpu|mps|cuda(:\d+)?)")


def _image_size_type(text: str) -> int:
    """``--image-size``: an integer from 32 to :data:`MAX_IMAGE_SIZE`."""
    value = int_type(minimum=32)(text)
    if value > MAX_IMAGE_SIZE:
        raise argparse.ArgumentTypeError(f"must be an integer from 32 to {MAX_IMAGE_SIZE}, got {text!r}")
    return value


def _device_type(text: str) -> str:
    """``--device``: auto, cpu, cuda, cuda:N or mps (whether it is present is checked before training starts)."""
    if not _DEVICE.fullmatch(text.strip().lower()):
        raise argparse.ArgumentTypeError(f"must be auto, cpu, cuda, cuda:N or mps, got {text!r}")
    return text.strip().lower()


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "train-crossview", help="train the cross-view (street vs satellite) encoders of the crossview back end",
        description="Train two ConvNeXt encoders (street, satellite; 768-d, no weight sharing) with the paper's "
        "recipe: symmetric InfoNCE, AdamW, ReduceLROnPlateau, FOV augmentation over 70/90/120 deg, optional hard "
        "negatives by GPS distance. DATA is a synthetic city folder (panorama crops against satellite tiles), a "
        "CVUSA-layout CSV (rows 'aerial path, ground path', relative to the CSV's folder) or a VIGOR split file "
        "(splits/<City>/*.txt). Writes OUT/model.safetensors, best.safetensors, history.json, curves.png and "
        "train_state.pt (rerun with --resume to continue an interrupted run). With --eval-only, evaluates --weights "
        "instead (stage 1 alone) and writes OUT/eval.json.")
    p.add_argument("--data", type=Path, required=True, help="training data: city folder, .csv or VIGOR .txt split")
    p.add_argument("--val-data", type=Path, default=None,
                   help="held-out data of the same kinds (default: hold out the east-most --val-fraction of DATA)")
    p.add_argument("--val-fraction", type=float_type(minimum=0, exclusive=True), default=0.2,
                   help="share of DATA's locations held out when there is no --val-data (default 0.2)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--arch", choices=_ARCHS, default="convnext_tiny", help="encoder architecture (default the "
                   "paper's convnext_tiny)")
    p.add_argument("--small", action="store_true", help="CPU-sized encoders (the same as --arch cpu_small)")
    p.add_argument("--image-size", type=_image_size_type, default=128,
                   help=f"satellite S x S and street S x 3S/4 pixels (default 128, at most {MAX_IMAGE_SIZE})")
    p.add_argument("--epochs", type=int_type(minimum=1), default=50)
    p.add_argument("--batch-size", type=int_type(minimum=2), default=32)
    p.add_argument("--lr", type=float_type(minimum=0, exclusive=True), default=1e-4, help="AdamW (default 1e-4)")
    p.add_argument("--weight-decay", type=float_type(minimum=0), default=0.01)
    p.add_argument("--plateau-patience", type=int_type(minimum=0), default=2,
                   help="ReduceLROnPlateau patience in epochs (halves the rate)")
    p.add_argument("--fovs", default="70,90,120", help="training fields of view, degrees (default 70,90,120)")
    p.add_argument("--val-fov", type=float_type(minimum=0, exclusive=True), default=90.0)
    p.add_argument("--yaw", choices=["road", "uniform"], default=None,
                   help="street-view yaws: along the road (synthetic default, as its queries look) or uniform")
    p.add_argument("--hard-negatives", action="store_true",
                   help="build batches from geographically nearest locations (needs positions)")
    p.add_argument("--hard-negative-group", type=int_type(minimum=2), default=4)
    p.add_argument("--north-up", action="store_true",
                   help="keep tiles north up instead of turning them to the street view's heading")
    p.add_argument("--nodes", choices=["all", "primary"], default="all",
                   help="synthetic city: train on every node or on junctions only")
    p.add_argument("--pano-centre-bearing", type=float, default=0.0,
                   help="CSV/VIGOR: bearing the panoramas' centre column faces (default 0, north)")
    p.add_argument("--init", type=Path, default=None,
                   help="a timm/Sample4Geo ConvNeXt backbone (.safetensors or torch file) for both encoders")
    p.add_argument("--device", type=_device_type, default="auto",
                   help="auto (CUDA when present), cpu, cuda, cuda:N, mps")
    p.add_argument("--threads", type=int_type(minimum=1), default=None, help="torch CPU threads")
    p.add_argument("--seed", type=int_type(minimum=0), default=0)
    p.add_argument("--checkpoint-every", type=int_type(minimum=0), default=0, help="also save every N steps")
    p.add_argument("--max-steps", type=int_type(minimum=1), default=None,
                   help="stop after N steps in this run (state saved; --resume continues)")
    p.add_argument("--resume", action="store_true", help="continue the run saved in OUT")
    p.add_argument("--eval-only", action="store_true", help="evaluate --weights on --val-data (or DATA)")
    p.add_argument("--weights", type=Path, default=None, help="with --eval-only: the checkpoint to evaluate")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_run)
    add_allow_outside_paths_flag(p)   # after set_defaults: it wraps _run


def _kind(path: Path, flag: str) -> str:
    if path.is_dir():
        input_folder(path, flag, "synthetic city folder")
        if not (path / "manifest.json").is_file():
            raise UsageError(f"{{name}} {path}: no manifest.json, so not a complete synthetic city; give a city "
                             "folder (peng-geo synth), a CVUSA-layout .csv or a VIGOR split .txt", flag=flag,
                             argument=flag)
        return "synth"
    input_file(path, flag, "data file")
    if path.suffix.lower() == ".csv":
        return "csv"
    if path.suffix.lower() == ".txt":
        return "vigor"
    raise UsageError(f"{{name}} {path}: unknown data kind {path.suffix or '(no extension)'!r}; give a synthetic city "
                     "folder, a CVUSA-layout .csv or a VIGOR split .txt", flag=flag, argument=flag)


def _pairs(path: Path, kind: str, args: argparse.Namespace, pano_width: int):
    from peng_geo.crossview.data import CsvPairs, SynthPairs, VigorPairs
    if kind == "synth":
        p = SynthPairs(path, nodes=args.nodes, pano_width=pano_width)
        p.yaw_policy = args.yaw or "road"
        return p
    cls = CsvPairs if kind == "csv" else VigorPairs
    p = cls(path, pano_centre_bearing_deg=args.pano_centre_bearing, pano_width=pano_width)
    p.yaw_policy = args.yaw or "uniform"
    return p


def _run(args: argparse.Namespace) -> int:
    try:
        fovs = tuple(float(f) for f in args.fovs.split(","))
    except ValueError:
        raise UsageError(f"{{name}} must be comma-separated degrees such as 70,90,120, got {args.fovs!r}",
                         flag="--fovs", argument="fovs") from None
    if not fovs or not all(0 < f < 180 for f in fovs):
        raise UsageError(f"{{name}} must be degrees in (0, 180), got {args.fovs!r}", flag="--fovs", argument="fovs")
    if args.eval_only:
        if args.weights is None:
            raise UsageError("{name} is needed with --eval-only", flag="--weights", argument="weights")
        input_file(args.weights, "--weights", "checkpoint")
    elif args.weights is not None:
        raise UsageError("{name} is only for --eval-only (to start training from a backbone, use --init)",
                         flag="--weights", argument="weights")
    if args.init is not None:
        input_file(args.init, "--init", "backbone checkpoint")
    output_folder(args.out, "--out")
    state = args.out / "train_state.pt"
    if not args.eval_only and state.is_file() and not args.resume:
        raise UsageError(f"{{name}} {args.out} already holds a training run (train_state.pt); pass --resume to "
                         "continue it or choose another folder", flag="--out", argument="out")
    if args.resume and args.eval_only:
        raise UsageError("{name} continues a training run; it does not apply to --eval-only", flag="--resume",
                         argument="resume")
    if args.resume and not state.is_file():
        # Starting afresh instead would silently throw away what the user believes is being continued.
        raise UsageError(f"{{name}}: {args.out} holds no saved training run (no train_state.pt); check --out, or "
                         "leave out --resume to start a new run", flag="--resume", argument="resume")
    kind = _kind(args.data, "--data")
    val_kind = _kind(args.val_data, "--val-data") if args.val_data is not None else None
    if args.val_data is None and not 0 < args.val_fraction < 1:
        raise UsageError(f"{{name}} must be in (0, 1), got {args.val_fraction}", flag="--val-fraction",
                         argument="val_fraction")

    import torch
    from peng_geo.crossview.model import choose_device
    # 'cuda' without CUDA (choose_device's CrossViewError) or mps without it fails now, before the data is read.
    if choose_device(args.device).type == "mps" and not torch.backends.mps.is_available():
        raise UsageError("{name} mps was asked for but is not available here; use cpu or auto", flag="--device",
                         argument="device")
    if args.threads:
        torch.set_num_threads(args.threads)
    from peng_geo.crossview.data import spatial_split
    from peng_geo.crossview.train import TrainConfig, evaluate_pairs, evaluate_queries, train
    arch = "cpu_small" if args.small else args.arch
    pano_width = max(256, 4 * args.image_size * 2)     # ~2x the crops' angular resolution at 90 deg

    if args.eval_only:
        from peng_geo.crossview.checkpoint import load_model
        from peng_geo.crossview.model import choose_device
        device = choose_device(args.device)
        model, report = load_model(args.weights, device=device)
        target, tkind = (args.val_data, val_kind) if args.val_data is not None else (args.data, kind)
        pairs = _pairs(target, tkind, args, max(256, 8 * model.spec.street_size[0]))
        result = {"weights": str(args.weights), "load": report.summary(),
                  "pairs": evaluate_pairs(model, pairs, fov=args.val_fov, seed=args.seed, device=device)}
        if tkind == "synth":
            result["queries"] = evaluate_queries(target, args.weights, nodes="primary", device=args.device,
                                                 index_dir=args.out / "index")
            result["queries_all_nodes"] = evaluate_queries(target, args.weights, nodes="all", device=args.device,
                                                           index_dir=args.out / "index")
        from peng_geo.fileio import atomic_write_json
        atomic_write_json(args.out / "eval.json", result, indent=1)
        m = result["pairs"]
        print(f"{pairs.name}: recall@1 {m['r@1']:.3f} @5 {m['r@5']:.3f} (chance {m['chance@5']:.3f}) @10 "
              f"{m['r@10']:.3f} @1% {m['r@1%']:.3f} over N={m['n']}")
        for key in ("queries", "queries_all_nodes"):
            if key in result:
                q = result[key]
                print(f"queries ({q['nodes']} nodes): recall@1 {q['recall@1']:.3f} @5 {q['recall@5']:.3f} (chance "
                      f"{q['chance@5']:.3f}) @10 {q['recall@10']:.3f} over {q['queries']} queries, "
                      f"{q['junctions']} junctions")
        print(f"wrote {args.out / 'eval.json'}")
        return 0

    cfg = TrainConfig(arch=arch, image_size=args.image_size, heading_aligned=not args.north_up, epochs=args.epochs,
                      batch_size=args.batch_size, lr=args.lr, weight_decay=args.weight_decay,
                      plateau_patience=args.plateau_patience, fovs=fovs, val_fov=args.val_fov,
                      hard_negatives=args.hard_negatives, hard_negative_group=args.hard_negative_group,
                      seed=args.seed, device=args.device, checkpoint_every=args.checkpoint_every,
                      init=str(args.init) if args.init else None)
    pairs = _pairs(args.data, kind, args, pano_width)
    if args.val_data is not None:
        train_set, val_set = pairs, _pairs(args.val_data, val_kind, args, pano_width)
    else:
        train_set, val_set = spatial_split(pairs, args.val_fraction)
    print(f"training on {train_set.name}: {len(train_set)} locations; validating on {val_set.name}: "
          f"{len(val_set)}; {cfg.arch}, {cfg.spec.street_size[0]}x{cfg.spec.street_size[1]} street / "
          f"{cfg.spec.satellite_size[0]}px satellite, device {cfg.device}")
    result = train(cfg, train_set, val_set, args.out, resume=args.resume, progress=not args.quiet,
                   max_steps=args.max_steps)
    if result["final"] is None:
        print(f"stopped after step {result['stopped_at']}; state saved in {args.out} (rerun with --resume)")
    else:
        print(f"wrote {args.out / 'model.safetensors'} (and best.safetensors, curves.png, history.json)")
        print(json.dumps({k: v for k, v in result["final"].items() if k.startswith("val_r") or k == "val_chance@5"}))
    return 0
