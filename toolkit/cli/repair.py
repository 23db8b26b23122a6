"""``semmap repair``: depth images, folders of them, or a session's depth topic, through the bilateral fill."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click
import numpy as np

from toolkit.cli.main import CONTEXT
from toolkit.cli.options import config_option
from toolkit.config import PipelineConfig, RepairConfig, load_config
from toolkit.depthio import load_depth, save_depth_png
from toolkit.errors import UsageError
from toolkit.repair import RepairResult, repair_depth

__all__ = ["repair_cmd", "run_repair"]

IMAGE_EXT = {".png", ".pgm", ".tif", ".tiff", ".exr", ".pfm", ".npy"}


def _preview(path: Path, before: np.ndarray, res: RepairResult) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from toolkit.files import atomic_output

    valid = before[before > 0]
    vmin, vmax = (float(np.percentile(valid, 1)), float(np.percentile(valid, 99))) if valid.size else (0.0, 1.0)
    cmap = plt.get_cmap("turbo").with_extremes(bad="black")
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    ax[0].imshow(np.ma.masked_equal(before, 0), cmap=cmap, vmin=vmin, vmax=vmax)
    ax[0].set_title(f"before: {(before == 0).mean():.1%} invalid (black)")
    im = ax[1].imshow(np.ma.masked_equal(res.depth, 0), cmap=cmap, vmin=vmin, vmax=vmax)
    ax[1].set_title(f"after: {res.fill_fraction:.1%} of the invalid pixels filled")
    fig.colorbar(im, ax=ax[:2], label="m", fraction=0.03)
    state = np.zeros((*before.shape, 3))
    state[before > 0] = (0.75, 0.75, 0.75)
    state[res.filled] = (0.1, 0.6, 1.0)
    state[res.unfilled] = (0.9, 0.1, 0.1)
    ax[2].imshow(state)
    ax[2].set_title("grey valid, blue filled, red left unfilled")
    for a in ax:
        a.set_xticks([])
        a.set_yticks([])
    with atomic_output(path) as tmp:
        fig.savefig(tmp, dpi=80, format="png")
    plt.close(fig)


def _guide_for(guide_path: str | None, name: str, shape: tuple[int, ...], folder: bool) -> np.ndarray | None:
    if guide_path is None:
        return None
    import cv2

    p = Path(guide_path)
    if folder:
        cands = list(p.glob(Path(name).stem + ".*"))
        if not cands:
            raise UsageError(f"{p}: no guide image named {Path(name).stem}.* for {name}")
        p = cands[0]
    img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise UsageError(f"{p}: cannot read the guide image")
    if img.shape != shape:
        raise UsageError(f"{p}: guide is {img.shape[1]}x{img.shape[0]}, depth is {shape[1]}x{shape[0]}; register it first")
    return img.astype(np.float32)


def _one(src: np.ndarray, cfg: RepairConfig, guide: np.ndarray | None, out: Path, preview: bool) -> RepairResult:
    res = repair_depth(src, cfg, guide)
    save_depth_png(out, res.depth)
    if preview:
        _preview(out.with_name(out.stem + "_preview.png"), src, res)
    return res


def run_repair(
    input_path: str,
    out: str,
    cfg: RepairConfig,
    pipeline: PipelineConfig,
    depth_scale: float | None,
    guide_path: str | None,
    topic: str | None,
    limit: int | None,
    preview: bool,
    force: bool,
) -> None:
    """Repair INPUT into OUT (see ``semmap repair --help``)."""
    from tqdm import tqdm

    src = Path(input_path)
    dst = Path(out)
    if cfg.range_ref == "guide" and guide_path is None:
        raise UsageError("range_ref = guide needs --guide (a registered gray or color image, or a folder of them)")
    is_image = src.is_file() and src.suffix.lower() in IMAGE_EXT
    if is_image:
        if dst.is_dir():
            raise UsageError(f"{dst}: is a folder; give the repaired image's file name (e.g. {dst / (src.stem + '.png')})")
        if dst.exists() and not force:
            raise UsageError(f"{dst}: already exists; pass --force to overwrite")
        d = load_depth(src, depth_scale)
        res = _one(d, cfg, _guide_for(guide_path, src.name, d.shape, False), dst, preview)
        click.echo(
            f"wrote {dst}: {res.filled.sum()} pixels filled, {res.unfilled.sum()} left invalid ({res.fill_fraction:.1%} filled)"
        )
        return
    jobs: list[tuple[str, Any]] = []
    if src.is_dir() and not _is_session_dir(src):
        files = sorted(p for p in src.iterdir() if p.suffix.lower() in IMAGE_EXT)
        if not files:
            raise UsageError(f"{src}: no depth images ({', '.join(sorted(IMAGE_EXT))})")
        files = files[:limit]
        stems = [p.stem for p in files]
        # frame.png and frame.npy would both become frame.png: colliding names keep their type (frame_npy.png)
        jobs = [(p.stem + (f"_{p.suffix[1:].lower()}" if stems.count(p.stem) > 1 else "") + ".png", p) for p in files]
    dst.mkdir(parents=True, exist_ok=True)
    filled = unfilled = n = 0
    if jobs:
        for name, p in tqdm(jobs, desc="repair", unit="img", leave=False):
            target = dst / name
            if target.exists() and not force:
                continue  # resume: finished images are kept
            d = load_depth(p, depth_scale)
            res = _one(d, cfg, _guide_for(guide_path, p.name, d.shape, True), target, preview)
            filled += int(res.filled.sum())
            unfilled += int(res.unfilled.sum())
            n += 1
    else:
        from toolkit.session.decode import decode_depth, header_stamp_ns
        from toolkit.session.reader import open_session
        from toolkit.session.roles import detect_roles

        if guide_path is not None:
            raise UsageError("--guide is for image inputs; a session's depth is repaired with range_ref median or none")
        with open_session(src) as s:
            t = topic or detect_roles(s.topics, pipeline.session).depth
            if t is None or t not in s.topics:
                raise UsageError(f"{src}: no depth topic {'(' + t + ')' if t else 'detected'}; pass --topic")
            total = s.topics[t].count if limit is None else min(limit, s.topics[t].count)
            for msg in tqdm(s.messages([t]), total=total, desc="repair", unit="msg", leave=False):
                if n >= total:
                    break
                obj = s.decode(msg)
                target = dst / f"{header_stamp_ns(obj)}.png"
                n += 1
                if target.exists() and not force:
                    continue
                d = decode_depth(obj, pipeline.session.depth_unit_m, where=f"{src}: {t}")
                res = _one(d, cfg, None, target, preview)
                filled += int(res.filled.sum())
                unfilled += int(res.unfilled.sum())
    total_inv = filled + unfilled
    share = f"{filled / total_inv:.1%}" if total_inv else "n/a"
    click.echo(f"wrote {n} repaired depth images to {dst}: {filled} pixels filled, {unfilled} left invalid ({share} filled)")


def _is_session_dir(p: Path) -> bool:
    return (p / "metadata.yaml").exists() or any(p.glob("*.db3")) or any(p.glob("*.mcap"))


def _repair_options(f: Callable[..., Any]) -> Callable[..., Any]:
    for opt in reversed(
        [
            click.option(
                "--range-ref", type=click.Choice(["median", "guide", "none"]), default=None, help="Override repair.range_ref."
            ),
            click.option("--backend", type=click.Choice(["numba", "torch"]), default=None, help="Override repair.backend."),
            click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default=None, help="Override repair.device."),
        ]
    ):
        f = opt(f)
    return f


def _repair_cfg(config_path: str | None, **over: Any) -> Any:
    cfg = load_config(config_path).repair
    return dataclasses.replace(cfg, **{k: v for k, v in over.items() if v is not None})


@click.command("repair", context_settings=CONTEXT)
@click.argument("input_path", metavar="INPUT", type=click.Path(exists=True))
@click.argument("out", type=click.Path())
@config_option
@_repair_options
@click.option(
    "--depth-scale",
    type=click.FloatRange(min=0, min_open=True, max=1e9),
    default=None,
    help="Units per metre of integer depth (default 1000 = mm; TUM: 5000).",
)
@click.option(
    "--guide",
    "guide_path",
    type=click.Path(exists=True),
    default=None,
    help="Registered gray/color image or folder (range_ref=guide).",
)
@click.option("--topic", default=None, help="Depth topic of a session INPUT (default: the detected depth role).")
@click.option("--limit", type=click.IntRange(min=1), default=None, help="Repair at most this many images/messages.")
@click.option("--preview", is_flag=True, help="Also write a colour-mapped before/after picture per image (<name>_preview.png).")
@click.option("--force", is_flag=True, help="Overwrite existing outputs.")
def repair_cmd(
    input_path: str,
    out: str,
    config_path: str | None,
    range_ref: str | None,
    backend: str | None,
    device: str | None,
    **rest: Any,
) -> None:
    """Fill invalid depth pixels with the paper's bilateral repair (window 11, range term).

    INPUT is a depth image (16-bit PNG/PGM, float TIFF/EXR in metres, .npy), a folder of them, or a
    session (bag, ROS2 folder, MCAP) whose depth topic is repaired. OUT is a 16-bit PNG in mm for one
    image, else a folder (one PNG per image or message, named by the image or the header stamp).

    \b
    Examples:
      semmap repair frame_depth.png repaired.png --preview
      semmap repair tum/depth/ repaired/ --depth-scale 5000
      semmap repair sim.bag repaired/ --limit 100
    """
    cfg = _repair_cfg(config_path, range_ref=range_ref, backend=backend, device=device)
    run_repair(input_path, out, cfg, load_config(config_path), **rest)
