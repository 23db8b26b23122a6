"""Environment and provenance: the machines and libraries every input was measured with."""

from __future__ import annotations

from reports.collect import Source, pointer
from reports.document import Section, Table, num
from reports.sections.context import BuildContext


def _env_table(ctx: BuildContext, src: Source, base: str, caption: str) -> Table:
    t = ctx.table(caption, ["item", "value"])
    for k, label in (("semmap", "semmap version"), ("commit", "semmap commit"), ("python", "Python"), ("platform", "platform"),
                     ("cpu", "CPU"), ("cpu_count", "CPUs"), ("usable_cpus", "usable CPUs"), ("gpu", "GPU")):  # fmt: skip
        t.add(label, [num(src, base + "/" + k, "d" if k.endswith("cpus") or k == "cpu_count" else "", optional=True)])
    for lib in src.get(base + "/libraries", {}) or {}:
        t.add(lib, [num(src, base + pointer("libraries", lib), optional=True)])
    return t


def environment_section(ctx: BuildContext) -> Section:
    s = Section("environment", "Environment and provenance")
    runs = ctx.inputs.replays
    if runs:
        t = ctx.table(
            "Replay runs: what produced them", ["run", "semmap", "commit", "config hash", "session", "session checksum"]
        )
        for r in runs:
            t.add(r.name, [num(r.run, "/semmap", optional=True), num(r.run, "/commit", optional=True), num(r.run, "/config_hash", optional=True),
                           num(r.run, "/session"), num(r.run, "/session_checksum", optional=True)])  # fmt: skip
        s.blocks.append(t)
        t = ctx.table("Replay runs: devices", ["run", "detector device", "detector runtime", "repair"])
        for r in runs:
            t.add(r.name, [num(r.run, "/device/detector", optional=True), num(r.run, "/device/runtime", optional=True), num(r.run, "/device/repair", optional=True)])  # fmt: skip
        s.blocks.append(t)
    bench = [b for bs in ctx.inputs.benches.values() for b in bs]
    if bench:
        t = ctx.table(
            "Benchmarks: the machine and thread budget each one recorded",
            ["file", "benchmark", "platform", "usable CPUs", "torch", "torch threads", "OpenCV threads", "load (1 min)"],
        )
        for b in bench:
            t.add(b.path.name, [num(b, "/benchmark"), num(b, "/environment/platform"), num(b, "/environment/usable_cpus", "d"),
                                num(b, "/environment/libraries/torch", optional=True), num(b, "/threads/torch", "d", optional=True),
                                num(b, "/threads/opencv", "d", optional=True), num(b, "/load_average/0", ".2f", optional=True)])  # fmt: skip
        s.blocks.append(t)
        for b in ctx.inputs.benches.get("replay", []):
            if isinstance(b.data.get("environment"), dict):
                s.blocks.append(_env_table(ctx, b, "/environment", f"Machine and libraries of {b.path.name}"))
    p = ctx.inputs.paper
    if p is not None and isinstance(p.data.get("environment"), dict):
        s.blocks.append(_env_table(ctx, p, "/environment", "Machine and libraries the reproduction ran on (paper.json)"))
    s.blocks.append(
        _env_table(ctx, ctx.env_src, "/environment", "Machine and libraries this report was built on (environment.json)")
    )
    return s
