"""The keys of semmap's JSON documents that other code reads: what each writer promises to write.

:data:`DOCUMENTS` names, per document (a replay's ``run.json``, a benchmark's envelope, an
evaluation, ...), the JSON pointers readers may rely on; ``*`` stands for any list index or key,
and a pointer ending in ``?`` may be absent (a CUDA figure on a machine without a GPU, an input
that was not given). ``semmap report`` reads nothing else (:func:`check_read`), and the test suite
checks both sides: every pointer the report reads is declared here, and every declared pointer
that is not optional is in what the writers write. Renaming a key is then a failing test, not a
blank table.
"""

from __future__ import annotations

from functools import cache

__all__ = ["DOCUMENTS", "SchemaError", "check_read", "declared", "missing_pointers", "shape_errors"]


class SchemaError(KeyError):
    """Code read a pointer that the schema of its document does not declare (a bug, not bad input)."""


_ENVIRONMENT = (
    "/environment/semmap",
    "/environment/commit",
    "/environment/python",
    "/environment/platform",
    "/environment/cpu",
    "/environment/cpu_count",
    "/environment/usable_cpus",
    "/environment/gpu",
    "/environment/libraries",
    "/environment/libraries/*",
)
"""What :func:`toolkit.provenance.environment` writes, under ``/environment``."""

_ENVELOPE = (
    "/benchmark",
    "/schema",
    "/semmap",
    *_ENVIRONMENT,
    "/load_average?",
    "/load_average/0?",
    "/threads",
    "/threads/usable_cpus",
    "/threads/torch",
    "/threads/opencv",
    "/goals",
    "/goals/*/value",
    "/goals/*/target",
    "/goals/*/unit",
    "/goals/*/higher_is_better",
    "/goals/*/met",
    "/goals_met",
)
"""What :func:`toolkit.bench.envelope` writes around every benchmark's own figures."""

_PRF = ("f1", "precision", "recall", "matched", "true_objects", "map_objects")

DOCUMENTS: dict[str, tuple[str, ...]] = {
    # a replay run folder (replay/outputs.py)
    "run": (
        "/semmap",
        "/commit",
        "/config_hash",
        "/config/detector/detect_every",
        "/session",
        "/session_checksum",
        "/session_seconds",
        "/seconds",
        "/x_real_time",
        "/frames_used",
        "/objects",
        "/peak_rss_mb",
        "/device/detector",
        "/device/runtime",
        "/device/repair",
        "/threads?",
        "/timings_ms_per_frame/read",
        "/timings_ms_per_frame/repair",
        "/timings_ms_per_frame/detect",
        "/timings_ms_per_frame/mgp",
        "/timings_ms_per_frame/localise",
        "/timings_ms_per_frame/fusion",
        "/mgp_stats?",
        "/mgp_stats/forward/propagated?",
        "/mgp_stats/forward/dropped?",
        "/mgp_stats/forward/kept_after_nms?",
        "/config?",
    ),
    "evaluation": (
        "/mean_f1",
        "/mean_position_error_m",
        "/mean_footprint_iou",
        "/per_class",
        *(f"/per_class/*/{k}" for k in _PRF),
        "/per_class/*/ignored?",
        "/footprint_iou_per_class",
        "/footprint_iou_per_class/*",
        "/strict/mean_f1",
        "/strict/per_class/*/f1",
        "/strict/per_class/*/matched",
        "/frames?",
        "/frames/with_mgp/precision?",
        "/frames/with_mgp/recall?",
        "/frames/without_mgp/precision?",
        "/frames/without_mgp/recall?",
        "/frames/without_mgp/tp?",
        "/frames/without_mgp/fn?",
        "/errors?",
        *(f"/errors/{kind}/*/{k}?" for kind in ("missed", "false") for k in ("id", "label", "cause", "why", "centre/*")),
    ),
    "semantic_map": (
        "/objects",
        "/objects/*/label",
        "/objects/*/cells",
        "/objects/*/probability",
        "/objects/*/centre_m",
        "/objects/*/centre_m/*",
        "/objects/*/world_rect_m",
        "/objects/*/world_rect_m/*",
        "/objects/*/evidence_detected",
        "/objects/*/evidence_propagated",
    ),
    # benchmarks (toolkit/bench, training/bench.py, replay/bench.py): the envelope and their own figures
    "bench/repair": (
        *_ENVELOPE,
        "/results",
        "/results/cv2_inpaint_telea_r5/frames_per_s",
        "/results/numba_median_batch1/frames_per_s",
        "/results/numba_median_batch1/vs_telea",
        "/results/numba_guide_batch1/frames_per_s",
        "/results/numba_guide_batch1/vs_telea",
        "/results/numba_none_batch1/frames_per_s",
        "/results/numba_none_batch1/vs_telea",
        "/results/*/batch1_on_device_fps?",
        "/results/*/batch1_with_copies_fps?",
        "/results/torch_cpu_median/batch1_on_device_fps",
        "/results/torch_cpu_median/batch1_with_copies_fps",
    ),
    "bench/detect": (
        *_ENVELOPE,
        "/models",
        "/models/light_l",
        "/models/light_l/gflops",
        "/models/light_l/params_total",
        "/models/light_l/semmap_torch_cpu_batch1_fps",
        "/models/light_l/semmap_onnxruntime_cpu_batch1_fps",
        "/models/light_l/torchvision_ssd_cpu_batch1_fps",
        "/models/vgg16?",
        "/models/vgg16/gflops?",
        "/models/vgg16/params_total?",
        "/models/vgg16/torchvision_ssd_cpu_batch1_fps?",
    ),
    "bench/mgp": (
        *_ENVELOPE,
        "/boxes",
        "/propagator_ms_per_frame",
        "/literal_per_box_ms_per_frame",
        "/speedup_vs_literal",
        "/goal_ms",
    ),
    "bench/fusion": (
        *_ENVELOPE,
        "/visible_cells_per_frame",
        "/visibility_ms",
        "/update_ms",
        "/updates_per_s",
        "/updates_per_s_with_visibility",
        "/goal_updates_per_s",
    ),
    "bench/replay": (
        *_ENVELOPE,
        "/session",
        "/detector",
        "/cases",
        "/cases/*/detect_every",
        "/cases/*/mgp",
        "/cases/*/frames",
        "/cases/*/frames_per_s",
        "/cases/*/x_real_time",
        "/cases/*/ms_per_frame/detect",
        "/cases/*/ms_per_frame/mgp",
        "/cases/*/peak_rss_mb",
        "/cases/*/objects",
        "/cases/*/frame_recall?",
        "/cases/*/workers?",
        "/cases/*/x_sequential?",
        "/cases/*/x_real_time_rounds?",
    ),
    "bench/replay_scaling": (
        *_ENVELOPE,
        "/detector",
        "/frames",
        "/grid_growth",
        "/cases",
        "/cases/*/color_size",
        "/cases/*/grid_cells",
        "/cases/*/map_cells",
        "/cases/*/map_cells/0",
        "/cases/*/map_cells/1",
        "/cases/*/frames",
        "/cases/*/ms_per_frame",
        "/cases/*/frames_per_s",
        "/cases/*/x_real_time",
        "/cases/*/stage_ms_per_frame/read",
        "/cases/*/stage_ms_per_frame/repair",
        "/cases/*/stage_ms_per_frame/detect",
        "/cases/*/stage_ms_per_frame/localise",
        "/cases/*/peak_rss_mb",
    ),
    "bench/read": (
        *_ENVELOPE,
        "/session",
        "/images/mb_per_s",
        "/baseline_anyreader/mb_per_s",
        "/images_vs_baseline",
        "/frames/frames_per_s",
    ),
    "bench/simulate": (
        *_ENVELOPE,
        "/frames",
        "/color",
        "/formats",
        "/formats/*/seconds",
        "/formats/*/frames_per_s",
        "/formats/*/ratio_to_cast_only",
        "/formats/*/bytes",
    ),
    # evaluations (semmap eval repair / eval detect)
    "eval_repair": (
        "/sources",
        "/sources/*/methods/*/own/rmse_m",
        "/sources/*/methods/*/own/filled",
        "/sources/*/methods/*/common/rmse_m",
        "/sources/*/methods/*/common/mae_m",
        "/sources/*/methods/*/common/rel",
        "/sources/*/methods/*/common/delta_1.25",
        "/sources/*/methods/*/common/delta_1.05",
        "/sources/masked_real/samples?",
        "/config",
    ),
    "eval_detect": (
        "/voc_map",
        "/voc07_map",
        "/coco_map",
        "/coco_ap50",
        "/coco_ap75",
        "/per_class",
        "/per_class/*/ap",
        "/per_class/*/ap_07",
        "/per_class/*/positives",
    ),
    # semmap report paper's record (reports/paper.py)
    "paper": (
        "/quick",
        "/seconds",
        "/detect_every",
        "/detector",
        "/detector/kind",
        "/detector/weights",
        "/detector/weights_checksum",
        "/dataset",
        "/dataset/images",
        "/dataset/per_world",
        "/dataset/seed",
        "/dataset/size/*",
        "/sessions",
        "/sessions/*/world",
        "/sessions/*/seed",
        "/sessions/*/frames",
        "/sessions/*/format",
        "/sessions/*/color_size/*",
        "/steps",
        "/steps/*/name",
        "/steps/*/reused",
        "/steps/*/seconds",
        *_ENVIRONMENT,
    ),
    # the machine a report was built on (reports/build.py)
    "environment": ("/built", "/semmap", *_ENVIRONMENT),
    # the paper's own tables (reports/paper_values.py), and training runs (training/train.py)
    "paper_values": ("/table2", "/table3", "/table4"),
    "train_metrics": tuple(
        f"/*/{k}" for k in ("epoch", "iterations", "lr", "loss", "loss_cls", "loss_box", "val_voc_map", "val_coco_map", "seconds")
    ),
    "train_summary": ("/out", "/epochs", "/best_val_voc_map", "/classes"),
    "checkpoint": ("/classes", "/base_net", "/input_size", "/epoch", "/command", "/dataset/path"),
}


def _tokens(pointer: str) -> tuple[str, ...]:
    return tuple(pointer.strip("/").split("/")) if pointer not in ("", "/") else ()


@cache
def _patterns(doc: str) -> tuple[tuple[tuple[str, ...], bool], ...]:
    return tuple((_tokens(p.rstrip("?")), p.endswith("?")) for p in DOCUMENTS.get(doc, ()))


def declared(doc: str, pointer: str) -> bool:
    """Whether ``pointer`` (or a pointer it lies under) is declared for document ``doc``."""
    toks = _tokens(pointer)
    return any(len(pat) <= len(toks) and all(p in ("*", t) for p, t in zip(pat, toks, strict=False)) for pat, _ in _patterns(doc))


def check_read(doc: str, pointer: str) -> None:
    """Refuse a read of an undeclared pointer (:class:`SchemaError`)."""
    if not declared(doc, pointer):
        raise SchemaError(f"{doc}: {pointer!r} is read but not declared in toolkit.schema.DOCUMENTS")


def missing_pointers(doc: str, data: object) -> list[str]:
    """The declared, not optional pointers of ``doc`` that ``data`` lacks (``*``: every element of a
    list or value of a dict must have the rest; an empty one has nothing to lack)."""

    def has(node: object, toks: tuple[str, ...]) -> bool:
        if not toks:
            return True
        head, rest = toks[0], toks[1:]
        if isinstance(node, dict):
            kids = list(node.values()) if head == "*" else ([node[head]] if head in node else [])
        elif isinstance(node, list):
            kids = list(node) if head == "*" else [node[int(head)]] if head.isdigit() and int(head) < len(node) else []
        else:
            return False
        return all(has(k, rest) for k in kids) if head == "*" else bool(kids) and has(kids[0], rest)

    return ["/" + "/".join(pat) for pat, optional in _patterns(doc) if not optional and not has(data, pat)]


def shape_errors(doc: str, data: object) -> list[str]:
    """Where ``data`` holds a plain value in place of an object or list that ``doc`` declares keys
    under (``/per_class`` a number, ``/timings_ms_per_frame`` a string; ``null`` counts as absent):
    one ``"<pointer> is a <type>"``
    per such place. A reader checks this once when it loads a document, so no later lookup walks
    into a string or a number."""
    containers = {pat[:i] for pat, _ in _patterns(doc) for i in range(len(pat))}
    out: list[str] = []

    def walk(node: object, toks: tuple[str, ...], path: str) -> None:
        if toks in containers:
            if node is None:  # null: the part is absent (no MGP, no GPU)
                return
            if not isinstance(node, dict | list):
                out.append(f"{path or '/'} is a {type(node).__name__}, not an object or list")
                return
        else:
            return
        items = node.items() if isinstance(node, dict) else enumerate(node)
        for k, v in items:
            for cand in ((*toks, str(k)), (*toks, "*")):
                if cand in containers:
                    walk(v, cand, f"{path}/{k}")
                    break

    walk(data, (), "")
    return out
