"""What was run: sessions, detector, configuration."""

from __future__ import annotations

from reports.collect import pointer
from reports.document import Para, Section, num, text
from reports.sections.context import BuildContext


def setup_section(ctx: BuildContext) -> Section | None:
    p = ctx.inputs.paper
    if p is None:
        return None
    s = Section("setup", "Reproduction setup (semmap report paper)")
    det = p.get("/detector")
    mode = "quick (CI-sized)" if p.get("/quick") else "full"
    s.blocks.append(
        Para(
            f"This report was produced by 'semmap report paper' in {mode} mode: it simulated the sessions and the "
            "labelled dataset below, ran the repair and detector benchmarks and evaluations, replayed every session with "
            "and without MGP, and built this report from what those steps wrote."
        )
    )
    if det.get("note"):
        s.blocks.append(Para(str(det["note"]), note=True))
    if p.get("/quick"):
        s.blocks.append(
            Para(
                "Quick mode times each benchmark case for a fraction of a second and replays 2-second sessions: its speeds are "
                "rough and its recall figures rest on few frames. Run without --quick for the full-size figures.",
                note=True,
            )
        )
    t = ctx.table("Detector used by the replays", ["item", "value"])
    t.add("kind", [num(p, "/detector/kind")])
    t.add("weights", [num(p, "/detector/weights", optional=True)])
    t.add("weights checksum", [num(p, "/detector/weights_checksum", optional=True)])
    t.add("detect every N frames", [num(p, "/detect_every", "d")])
    s.blocks.append(t)
    t = ctx.table("Simulated sessions", ["session", "world", "seed", "frames", "color width px", "color height px", "format"])
    for k, ses in enumerate(p.get("/sessions")):
        base = pointer("sessions", k)
        t.add(ses["name"], [num(p, base + "/world"), num(p, base + "/seed", "d"), num(p, base + "/frames", "d"),
                            num(p, base + "/color_size/0", "d"), num(p, base + "/color_size/1", "d"), num(p, base + "/format")])  # fmt: skip
    s.blocks.append(t)
    if p.get("/dataset", None):
        t = ctx.table(
            "Simulated labelled dataset (detector evaluation)",
            ["dataset", "images", "width px", "height px", "per world", "seed"],
        )
        t.add("dataset", [num(p, "/dataset/images", "d"), num(p, "/dataset/size/0", "d"), num(p, "/dataset/size/1", "d"),
                          num(p, "/dataset/per_world", "d"), num(p, "/dataset/seed", "d")])  # fmt: skip
        s.blocks.append(t)
    t = ctx.table("Steps of the reproduction", ["step", "seconds", "reused from an earlier run"])
    for k, _ in enumerate(p.get("/steps")):
        t.add(
            str(p.get(pointer("steps", k, "name"))),
            [num(p, pointer("steps", k, "seconds"), ".1f"), num(p, pointer("steps", k, "reused"))],
        )
    t.add("total", [num(p, "/seconds", ".1f"), text("")])
    s.blocks.append(t)
    return s
