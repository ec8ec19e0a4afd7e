"""From `selfcal train` arguments to a ready Trainer. Every user mistake is found here, before step 1."""
from __future__ import annotations

import argparse
import dataclasses
import shlex
import sys
from pathlib import Path

from selfcal_ros.core.cameras.models import PARAM_NAMES
from selfcal_ros.core.cameras.pinhole import PinholeCamera
from selfcal_ros.core.model import ModelConfig, SelfCalModel
from selfcal_ros.data.datasets import TripletDataset
from selfcal_ros.errors import UserError
from selfcal_ros.train.augment import Augment
from selfcal_ros.train.ddp import DistContext
from selfcal_ros.train.loop import FREEZABLE, LoopConfig
from selfcal_ros.train.sources import bag_clips, parse_int_list, synthetic_clips


def check_writable(out: Path) -> None:
    """Create `out` and prove a file can be written there (UserError otherwise)."""
    import tempfile

    try:
        out.mkdir(parents=True, exist_ok=True)
        # A unique probe: every DDP rank checks the same folder at the same time.
        with tempfile.NamedTemporaryFile(dir=out, prefix=".write_test"):
            pass
    except OSError as e:
        raise UserError(f"cannot write to the output folder {out} ({e.strerror or e})") from None


def parse_nominal(text: str | None) -> tuple[dict[str, float], tuple[int, int] | None] | None:
    """'fx,fy,cx,cy[,W,H]' -> ({"fx".."cy"}, (W, H) or None)."""
    if not text:
        return None
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        raise UserError(f"--nominal must be fx,fy,cx,cy[,width,height], got {text!r}") from None
    if len(v) not in (4, 6):
        raise UserError(f"--nominal must be fx,fy,cx,cy[,width,height], got {len(v)} numbers")
    size = (int(v[4]), int(v[5])) if len(v) == 6 else None
    return dict(zip(PARAM_NAMES, v[:4])), size


SOURCES = ("synthetic", "kitti", "bag")


def parse_sources(text: str) -> tuple[str, ...]:
    """--data 'synthetic,kitti' -> ("synthetic", "kitti"): known names, each once."""
    names = tuple(n.strip() for n in str(text).split(",") if n.strip())
    bad = [n for n in names if n not in SOURCES]
    if not names or bad or len(set(names)) != len(names):
        raise UserError(f"--data takes {', '.join(SOURCES)} or a comma list of them, each once; got {text!r}")
    return names


def build_clips(args: argparse.Namespace, width: int, height: int) -> list:
    """The training clips of every --data source (real ones --real-repeat times over, when mixed)."""
    sources = parse_sources(args.data)
    repeat = getattr(args, "real_repeat", 1)
    if repeat < 1:
        raise UserError(f"--real-repeat must be >= 1, got {repeat}")
    clips: list = []
    for source in sources:
        part = _source_clips(source, args, width, height)
        clips += part * (repeat if source != "synthetic" and len(sources) > 1 else 1)
    if len(sources) > 1:
        _check_one_camera(clips, width, height)
    return clips


def _source_clips(source: str, args: argparse.Namespace, width: int, height: int) -> list:
    if source == "synthetic":
        motions = [m.strip() for m in args.motions.split(",") if m.strip()]
        return synthetic_clips(motions, parse_int_list(args.seeds), args.frames, width, height,
                               nominal_error=args.nominal_error, pitch_roll=args.pitch_roll,
                               camera_model=getattr(args, "camera_model", None) or "pinhole")
    if source == "kitti":
        from selfcal_ros.train.kitti_source import kitti_clips

        if not args.kitti_root:
            raise UserError("--data kitti needs --kitti-root DIR")
        return kitti_clips(args.kitti_root, args.split, part="train")
    if not args.bags:
        raise UserError("--data bag needs --bags BAG [BAG ...]")
    return bag_clips(args.bags, width, height, max_gap_s=args.max_gap,
                     camera_model=getattr(args, "camera_model", None) or "pinhole")


def _check_one_camera(clips: list, width: int, height: int, tol: float = 0.02) -> None:
    """Mixed sources share the one K of the IntrinsicNet: their claimed cameras, at the network size, must agree
    within `tol` of the focal (in every parameter, as a fraction of fx)."""
    cams = [c.camera.scaled(width, height) for c in clips if c.camera is not None]
    if not cams or cams[0].model_name != "pinhole":
        return
    ref = cams[0]
    for c, cam in zip(clips, cams):
        worst = max(abs(getattr(cam, k) - getattr(ref, k)) for k in PARAM_NAMES) / ref.fx
        if worst > tol:
            raise UserError(f"mixed --data: clip {c.name} has a K {100 * worst:.1f} % of the focal away from "
                            f"{clips[0].name}'s; one K is trained for all clips, so mix only sources of one camera")


def choose_nominal(args: argparse.Namespace, dataset: TripletDataset, clips: list) -> PinholeCamera | None:
    """--nominal (at its own size, else the data's native size), else what the data claims, else None."""
    parsed = parse_nominal(args.nominal)
    if parsed is None:
        return dataset.nominal_camera()
    values, size = parsed
    size = size or next((c.native_size for c in clips if c.native_size), None) or (dataset.width, dataset.height)
    return PinholeCamera(size[0], size[1], **values).scaled(dataset.width, dataset.height)


ARCH_DEFAULTS = {"encoder": 18, "width": 640, "height": 192, "camera_model": "pinhole", "encoder_width": None,
                 "scales": "0,1,2,3"}
_ARCH_KEYS = {"encoder": "encoder_layers", "width": "width", "height": "height", "camera_model": "camera_model",
              "encoder_width": "encoder_width", "scales": "scales"}


def fill_architecture(args: argparse.Namespace) -> None:
    """Architecture options not given on the command line: from the --init/--resume checkpoint, else defaults."""
    from selfcal_ros.core.model import read_checkpoint

    source = args.resume or args.init
    saved = read_checkpoint(source)["config"] if source else {}
    for arg, key in _ARCH_KEYS.items():
        if getattr(args, arg, None) is None:
            value = saved.get(key, ARCH_DEFAULTS[arg])
            setattr(args, arg, ",".join(map(str, value)) if arg == "scales" and isinstance(value, list) else value)


def model_config(args: argparse.Namespace) -> ModelConfig:
    try:
        scales = tuple(int(s) for s in str(args.scales).split(","))
    except ValueError:
        raise UserError(f"--scales must be a comma list of 0..3, got {args.scales!r}") from None
    kwargs = dict(encoder_layers=args.encoder, width=args.width, height=args.height, camera_model=args.camera_model,
                  learn_intrinsics=not args.fixed_intrinsics, aspect_tie=not args.no_aspect_tie, scales=scales)
    if getattr(args, "encoder_width", None) is not None:
        if "encoder_width" not in {f.name for f in dataclasses.fields(ModelConfig)}:
            raise UserError("--encoder-width needs a ModelConfig with an encoder_width field")
        kwargs["encoder_width"] = args.encoder_width
    return ModelConfig(**kwargs)


def build_model(args: argparse.Namespace, config: ModelConfig, nominal: PinholeCamera | None) -> tuple[SelfCalModel, dict | None]:
    """New, --init or --resume model (+ the training state to resume)."""
    from selfcal_ros.train.state import read_training_state

    if args.resume and args.init:
        raise UserError("give --resume or --init, not both")
    if args.encoder_weights and not Path(args.encoder_weights).is_file():
        raise UserError(f"encoder weights not found: {args.encoder_weights}")
    if args.resume:
        state = read_training_state(args.resume)
        return SelfCalModel.load_checkpoint(args.resume, expect=config), state
    if args.init:
        model = SelfCalModel.load_checkpoint(args.init, expect=config)
        if nominal is not None:  # fine-tuning for another camera: start K from its claim, not the checkpoint's
            model.intrinsics.set_camera(nominal)
            model.intrinsics.aspect.fill_(nominal.fy / nominal.fx)
        return model, None
    return SelfCalModel(config, nominal=nominal, encoder_weights=args.encoder_weights), None


def parse_freeze(text: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in (text or "").split(",") if n.strip())
    bad = [n for n in names if n not in FREEZABLE]
    if bad:
        raise UserError(f"--freeze takes {', '.join(FREEZABLE)}; got {', '.join(bad)}")
    return names


def choose_augment(args: argparse.Namespace, learn_intrinsics: bool, nominal: PinholeCamera | None) -> Augment | None:
    """Jitter always (unless --no-augment); flip only when it cannot corrupt K: intrinsics fixed and cx central."""
    if args.no_augment:
        return None
    true_depth = args.gt_depth or args.depth_supervision > 0
    if args.flip == "auto":
        centred = nominal is not None and abs(nominal.cx - (nominal.width - 1) / 2) < 0.01 * nominal.width
        flip = not learn_intrinsics and centred and not true_depth
    else:
        flip = args.flip == "on"
        if flip and true_depth:
            raise UserError("--flip on cannot be combined with the true depth (it is not mirrored)")
    return Augment(flip=flip)


def build(args: argparse.Namespace, ctx: DistContext):
    """-> (model, dataset, LoopConfig, resume_state, out). Raises UserError for any bad input."""
    import torch

    out = Path(args.out)
    check_writable(out)
    if (args.steps is None) == (args.epochs is None):
        raise UserError("give exactly one of --steps or --epochs")
    uses_true_depth = args.gt_depth or args.depth_supervision > 0
    sources = parse_sources(args.data)
    if args.gt_depth and sources != ("synthetic",):
        raise UserError("--gt-depth needs --data synthetic alone (the only source with exact depth)")
    if args.depth_supervision > 0 and "synthetic" not in sources:
        raise UserError("--depth-supervision needs synthetic data (the only source with exact depth)")
    torch.manual_seed(args.seed)  # same initial weights on every rank and every rerun
    fill_architecture(args)
    config = model_config(args)
    clips = build_clips(args, config.width, config.height)
    probe = TripletDataset(clips, config.width, config.height)
    nominal = choose_nominal(args, probe, clips)
    augment = choose_augment(args, config.learn_intrinsics, nominal)
    if args.gt_pose and not args.gt_depth:
        raise UserError("--gt-pose needs --gt-depth (true translations only make sense with the true depth)")
    dataset = TripletDataset(clips, config.width, config.height, augment, seed=args.seed, with_depth=uses_true_depth,
                             with_pose=args.gt_pose)
    per_rank = len(dataset) // ctx.world_size
    if per_rank < args.batch:
        raise UserError(f"{len(dataset)} triplets is less than one batch of {args.batch} per rank "
                        f"({ctx.world_size} ranks)")
    steps_per_epoch = per_rank // args.batch
    steps = args.steps if args.steps is not None else args.epochs * steps_per_epoch
    model, resume = build_model(args, config, nominal)
    if resume is not None and resume["step"] >= steps:
        raise UserError(f"{args.resume} is at step {resume['step']}, already >= the {steps} steps asked for")
    run = {"command": shlex.join(["selfcal", *sys.argv[1:]]) if sys.argv else "", "seed": args.seed,
           "data": args.data, "triplets": len(dataset), "world_size": ctx.world_size, "batch": args.batch,
           "flip": bool(augment and augment.flip)}
    if args.bundle_every < 0:
        raise UserError(f"--bundle-every must be >= 0, got {args.bundle_every}")
    cfg = LoopConfig(steps=steps, batch=args.batch, lr=args.lr, lr_intrinsics=args.lr_intrinsics,
                     lr_step_epochs=args.lr_step, seed=args.seed, num_workers=args.num_workers,
                     checkpoint_every=args.checkpoint_every, amp=args.amp, tensorboard=args.tensorboard,
                     progress=not args.no_progress, freeze=parse_freeze(args.freeze), gt_depth=args.gt_depth,
                     gt_pose=args.gt_pose,
                     depth_supervision=args.depth_supervision, intrinsics_warmup=args.intrinsics_warmup,
                     bundle_every=args.bundle_every,
                     max_wall_s=60.0 * args.max_minutes,
                     half_model=args.half, run=run)
    return model, dataset, cfg, resume, out
