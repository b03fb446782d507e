#!/usr/bin/env python3
"""The book's benchmark tables, written from the results files in benches/results/.

A table in a chapter of docs/src sits between two marker comments that name its kind and
the results files it is made from:

    <!-- bench-table backbone benches/results/cpu-lavapipe-2026-12-14.json -->
    ...the table this script writes...
    <!-- /bench-table -->

A results file is what `stepp bench --json OUT` writes (it records the machine, the date and
the command beside the figures; `scripts/compare_slic.py --json` likewise), a report of
`stepp fuzz --json` or the figures `scripts/live_latency.sh` prints put beside the three,
or, for figures measured before that, the same fields transcribed from the run's printed
tables, with `provenance` saying so. To change a figure, re-measure: run the command, put
its JSON in benches/results/, point the marker at it and run this script. Nothing here
computes a figure the run did not report, but for the adaptation table's on/off ratios (two
of the run's figures divided) and the fuzz table's MiB and executions per second (from
`stepp fuzz`'s KiB and seconds).

    python3 scripts/bench_tables.py          # rewrite the tables in docs/src
    python3 scripts/bench_tables.py --check  # exit 1, with a diff, where a table differs

Python 3's standard library only: it runs before anything is built (and tests/docs.rs runs
its --check), so a figure changes without a rebuild of stepp.
"""

import argparse
import difflib
import json
import re
import sys
from pathlib import Path

OPEN = re.compile(r"^<!-- bench-table (\S+)((?: \S+)+) -->$")
CLOSE = "<!-- /bench-table -->"

MATMUL = {
    "outer": "matmul, outer product, B as K x N, 12x16 per invocation",
    "register": "matmul, register-blocked dot products, 16x4 per invocation",
    "tiled": "matmul, 64x64 workgroup tiles",
    "coop": "matmul, cooperative matrices",
}
ATTENTION = {
    "split": "attention, split (q k^T and p v on the outer kernel, online subgroup softmax)",
    "flash": "attention, flash (online softmax)",
    "coop": "attention, split on cooperative matrices",
}


class TableError(Exception):
    pass


# The fields read while the tables are written (`--fields`: what tests/docs.rs checks
# `stepp bench --json` still writes).
READ = set()


def need(d, key, where):
    """A field a table shows; its absence is an error naming the file and the field."""
    READ.add(key)
    if key not in d or d[key] is None:
        raise TableError(f"{where}: no `{key}`")
    return d[key]


def opt(d, key):
    """A field a table shows where the run has it (an empty cell where not)."""
    READ.add(key)
    return d.get(key)


def table(header, rows):
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def f(x, digits):
    return f"{x:.{digits}f}"


def backbone(runs):
    """Per backend, size and precision: backbone and frame (bench `results`)."""
    (name, run), = runs
    best = need(run, "best_matmul_gflops", name)
    header = ["backend", "size", "precision", "backbone ms (min)", "GFLOP/s",
              f"% of best matmul ({f(best, 1)} GFLOP/s)", "frame ms (min)",
              "frame / onnx backbone", "frames/s sequential", "two in flight"]
    rows = []
    for i, r in enumerate(need(run, "results", name)):
        w = f"{name}: results[{i}]"
        frac = opt(r, "fraction_of_best_matmul")
        rows.append([
            need(r, "backend", w), str(need(r, "size", w)), need(r, "precision", w),
            f(need(r, "backbone_min_ms", w), 0), f(need(r, "backbone_gflops", w), 1),
            "" if frac is None else f"{100 * frac:.0f}%",
            f(need(r, "frame_min_ms", w), 0), f(need(r, "frame_vs_onnx_backbone", w), 2) + "x",
            f(need(r, "frames_per_s_sequential", w), 2),
            f(need(r, "frames_per_s_pipelined", w), 2),
        ])
    return table(header, rows)


def kernel_cells(run, name, key):
    """{(kernel, precision): row} of a run's `matmul` or `attention` list."""
    cells = {}
    for i, r in enumerate(need(run, key, name)):
        w = f"{name}: {key}[{i}]"
        cells[(need(r, "kernel", w), need(r, "precision", w))] = r
    return cells


def kernels(runs):
    """The kernel classes: GFLOP/s per kernel and precision (bench `matmul`, `attention`)."""
    (name, run), = runs
    mm, at = kernel_cells(run, name, "matmul"), kernel_cells(run, name, "attention")
    precisions = [p for p in ("f32", "f16") if any(q == p for _, q in list(mm) + list(at))]
    best = max(mm.items(), key=lambda kv: need(kv[1], "gflops", name))[0][0] if mm else None
    rows = []
    for cells, names in ((mm, MATMUL), (at, ATTENTION)):
        for kernel, label in names.items():
            if not any(k == kernel for k, _ in cells):
                continue
            if cells is mm and kernel == best:
                label += " (the best)"
            row = [label]
            for p in precisions:
                c = cells.get((kernel, p))
                if c is None:
                    row.append("")
                    continue
                cell = f(need(c, "gflops", name), 1)
                if opt(c, "fraction_of_best_matmul") is not None:
                    cell += f" ({100 * c['fraction_of_best_matmul']:.0f}% of the best matmul)"
                row.append(cell)
            rows.append(row)
    return table(["kernel"] + [f"{p} GFLOP/s" for p in precisions], rows)


def slic(runs):
    """SLIC alone per kernel and size (bench `slic`)."""
    (name, run), = runs
    ms = {}
    for i, r in enumerate(need(run, "slic", name)):
        w = f"{name}: slic[{i}]"
        ms[(need(r, "kernel", w), need(r, "size", w))] = need(r, "min_ms", w)
    sizes = sorted({s for _, s in ms})
    adapter, threads = need(run, "adapter", name), need(run, "threads", name)
    labels = {"window": f"window kernel ({adapter})", "gather": f"gather kernel ({adapter})",
              "native": f"native, host ({threads} threads)"}
    rows = [[label] + [f(ms[(k, s)], 1) + " ms" if (k, s) in ms else "" for s in sizes]
            for k, label in labels.items() if any(kk == k for kk, _ in ms)]
    return table(["SLIC"] + [str(s) for s in sizes], rows)


def by_size(runs, key):
    """Each run's rows of `key` by size (the sizes of the first run, in its order)."""
    tables = []
    for name, run in runs:
        tables.append({need(r, "size", f"{name}: {key}[{i}]"): r
                       for i, r in enumerate(need(run, key, name))})
    for name, t in zip((n for n, _ in runs), tables):
        if list(t) != list(tables[0]):
            raise TableError(f"{name}: sizes {list(t)}, the first file's {list(tables[0])}")
    return list(tables[0]), tables


def cpu_only(runs):
    """The CPU-only frame against ONNX Runtime's backbone (bench `cpu_only`), one figure per
    run in each cell, the runs in the marker's order."""
    sizes, tables = by_size(runs, "cpu_only")

    def cell(s, get, fmt):
        return " / ".join(fmt(get(t[s], f"{n}: cpu_only size {s}"))
                          for (n, _), t in zip(runs, tables))

    def stage(key):
        return lambda r, w: need(need(r, "stages_median_ms", w), key, w + " stages_median_ms")

    rows = [[str(s),
             cell(s, lambda r, w: need(r, "onnx_backbone_min_ms", w), lambda x: f(x, 1)),
             cell(s, lambda r, w: need(r, "frame_min_ms", w), lambda x: f(x, 1)),
             cell(s, lambda r, w: need(r, "frame_vs_onnx_backbone", w), lambda x: f(x, 3) + "x"),
             cell(s, lambda r, w: need(r, "gpu_head_frame_vs_onnx_backbone", w),
                  lambda x: f(x, 3) + "x"),
             cell(s, stage("pooling_autoencoder_cost"), lambda x: f(x, 1)),
             cell(s, stage("slic"), lambda x: f(x, 1))] for s in sizes]
    adapter = need(runs[0][1], "adapter", runs[0][0])
    return table(["size", "ORT backbone ms (min)", "CPU-only frame ms (min)", "frame / backbone",
                  f"head on {adapter}: frame / backbone", "host head ms (median)",
                  "native SLIC ms (median)"], rows)


def adaptation(runs):
    """Frame latency with online adaptation on and off (bench `results[].adaptation`)."""
    (name, run), = runs
    rows = []
    for i, r in enumerate(need(run, "results", name)):
        a = opt(r, "adaptation")
        if a is None:
            continue
        w = f"{name}: results[{i}].adaptation"
        on50, off50 = need(a, "on_p50_ms", w), need(a, "off_p50_ms", w)
        on95, off95 = need(a, "on_p95_ms", w), need(a, "off_p95_ms", w)
        rows.append([
            str(need(r, "size", w)),
            f"{f(on50, 1)} / {f(off50, 1)} ms ({f(on50 / off50, 2)}x)",
            f"{f(on95, 1)} / {f(off95, 1)} ms ({f(on95 / off95, 2)}x)",
            f"{need(a, 'steps', w)}, {need(a, 'models', w)}, {need(a, 'rows', w)}",
        ])
    if not rows:
        raise TableError(f"{name}: no results row has `adaptation`")
    return table(["size", "p50 on / off", "p95 on / off", "steps, models, rows during the run"],
                 rows)


def kernel_runs(runs):
    """GFLOP/s per kernel, one column per run (bench `matmul`, `attention`), in one precision:
    runs side by side whose machine or settings differ (the marker's order)."""
    cells = [(kernel_cells(r, n, "matmul"), kernel_cells(r, n, "attention")) for n, r in runs]
    precisions = {p for mm, at in cells for _, p in list(mm) + list(at)}
    if len(precisions) != 1:
        raise TableError(f"{', '.join(n for n, _ in runs)}: precisions {sorted(precisions)}, "
                         "this table shows one")
    (p,) = precisions
    first = runs[0][1]
    shape = opt(first, "coop_shape")
    head = f"kernel ({need(first, 'adapter', runs[0][0])} {need(first, 'driver', runs[0][0])}"
    head += f", {shape})" if shape else ")"
    rows = []
    for which, names, label in ((0, MATMUL, "matmul 2500x384x1536"),
                                (1, ATTENTION, "attention 2501 tokens")):
        for kernel in names:
            got = [(n, c[which].get((kernel, p))) for (n, _), c in zip(runs, cells)]
            if all(g is None for _, g in got):
                continue
            rows.append([f"{label}, {kernel}"] + ["" if g is None else f(need(g, "gflops", n), 1)
                                                  for n, g in got])
    return table([head] + [f"run {i + 1} {p} GFLOP/s" for i in range(len(runs))], rows)


def live(runs):
    """The live node's drops and latency (scripts/live_latency.sh, `live_latency`)."""
    (name, run), = runs
    ll = need(run, "live_latency", name)
    frames = need(ll, "frames", name + " live_latency")
    rows = []
    for i, r in enumerate(need(ll, "rows", name + " live_latency")):
        w = f"{name}: live_latency.rows[{i}]"
        q = need(r, "latency_ms", w)
        rows.append([need(r, "backbone", w), str(need(r, "published", w)),
                     str(need(r, "dropped", w)),
                     " / ".join(f(need(q, k, w + " latency_ms"), 0) for k in ("p50", "p95", "p99"))
                     + " ms"])
    return table(["backbone (ViT-S/14 at 224)", f"published of {frames}", "dropped (engine busy)",
                  "latency p50 / p95 / p99"], rows)


def slic_compare(runs):
    """stepp's SLIC against fast_slic and scikit-image (scripts/compare_slic.py --json)."""
    (name, run), = runs
    sc = need(run, "slic_compare", name)
    rows = []
    for i, r in enumerate(need(sc, "rows", name + " slic_compare")):
        w = f"{name}: slic_compare.rows[{i}]"
        rows.append([need(r, "photo", w), need(r, "method", w), str(need(r, "segments", w)),
                     "yes" if need(r, "all_connected", w) else "no",
                     f(need(r, "explained_variation", w), 4), f(need(r, "ms", w), 1)])
    return table(["photo", "method", "segments", "all connected", "explained variation", "ms"],
                 rows)


def fuzz(runs):
    """Fuzz campaigns, one row per target (`stepp fuzz --json`'s reports, under `fuzz`), the
    runs' rows one after another in the marker's order."""
    rows = []
    for name, run in runs:
        for i, r in enumerate(need(run, "fuzz", name)):
            w = f"{name}: fuzz[{i}]"
            kib, secs = opt(r, "peak_rss_kib"), opt(r, "seconds")
            mib = kib / 1024 if kib is not None else need(r, "peak_rss_mib", w)
            rate = need(r, "execs", w) / secs if secs else need(r, "execs_per_s", w)
            rows.append([need(r, "target", w), str(r["execs"]), str(need(r, "refused", w)),
                         str(need(r, "accepted", w)), str(len(need(r, "panics", w))),
                         opt(r, "died") or "0", f(need(r, "max_exec_ms", w), 1), f(mib, 0),
                         f(rate, 0)])
    return table(["target", "executions", "refused", "accepted", "panics", "aborts/hangs",
                  "slowest ms", "peak RSS MiB", "execs/s"], rows)


def batched(runs):
    """Two frames batched against two in turn, per backend and size (bench `batched`):
    whole frames, and the backbone alone (the engine batches only where it measures
    faster)."""
    (name, run), = runs
    rows = []
    for i, r in enumerate(need(run, "batched", name)):
        w = f"{name}: batched[{i}]"
        pair = lambda a, b, s: (f"{f(need(r, a, w), 0)} / {f(need(r, b, w), 0)} ms"
                                f" ({f(need(r, s, w), 2)}x)")
        rows.append([
            need(r, "backend", w), str(need(r, "size", w)), need(r, "precision", w),
            pair("frames_batched_min_ms", "frames_in_turn_min_ms", "frames_speedup"),
            pair("backbone_batched_min_ms", "backbone_in_turn_min_ms", "backbone_speedup"),
            str(need(r, "rounds", w)),
        ])
    return table(["backend", "size", "precision",
                  "two frames: batched / in turn, min (speed-up)",
                  "the backbone alone: batched / in turn, min (speed-up)", "rounds"], rows)


KINDS = {"batched": batched, "backbone": backbone, "kernels": kernels, "slic": slic, "cpu-only": cpu_only,
         "adaptation": adaptation, "kernel-runs": kernel_runs, "live": live,
         "slic-compare": slic_compare, "fuzz": fuzz}
# the kinds made from what `stepp bench --json` writes (live: scripts/live_latency.sh's
# figures, which it prints and does not write; slic-compare: scripts/compare_slic.py's;
# fuzz: `stepp fuzz --json`'s reports)
FROM_BENCH = {"batched", "backbone", "kernels", "slic", "cpu-only", "adaptation", "kernel-runs"}
BENCH_FIELDS = set()
PROVENANCE = ("machine", "date", "command")


def measured(runs):
    """A line per results file under its table: when, where and how it was measured."""
    lines = []
    for rel, run in runs:
        where = [run["machine"]]
        if run.get("adapter"):
            where.append(run["adapter"] + (f", {run['driver']}" if run.get("driver") else ""))
        if run.get("onnxruntime"):
            where.append(f"ONNX Runtime {run['onnxruntime']}")
        how = "; transcribed from the run's printed figures" if str(
            run.get("provenance", "")).startswith("transcribed") else ""
        lines.append(f"- Measured {run['date']}, {'; '.join(where)}: `{run['command']}` "
                     f"(`{rel}`{how}).")
    return lines


def load(root, rel, where):
    path = root / rel
    if not path.is_file():
        raise TableError(f"{where}: {rel} does not exist")
    try:
        run = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise TableError(f"{where}: {rel} is not JSON: {e}") from None
    for key in PROVENANCE:
        if not isinstance(run.get(key), str) or not run[key].strip():
            raise TableError(f"{where}: {rel} has no `{key}` (a results file records its "
                             "machine, date and command)")
    return rel, run


def render(root, text, where):
    """The chapter with each marked table written afresh from its results files."""
    out, lines, i = [], text.split("\n"), 0
    while i < len(lines):
        m = OPEN.match(lines[i])
        if not m:
            if lines[i].startswith("<!-- bench-table") or lines[i] == CLOSE:
                raise TableError(f"{where}:{i + 1}: a marker this script cannot read: {lines[i]}")
            out.append(lines[i])
            i += 1
            continue
        kind, files = m.group(1), m.group(2).split()
        at = f"{where}:{i + 1}"
        if kind not in KINDS:
            raise TableError(f"{at}: no table kind `{kind}` (kinds: {', '.join(KINDS)})")
        end = next((j for j in range(i + 1, len(lines)) if lines[j] == CLOSE), None)
        if end is None or any(OPEN.match(lines[j]) for j in range(i + 1, end)):
            raise TableError(f"{at}: `{CLOSE}` missing after this marker")
        runs = [load(root, rel, at) for rel in files]
        READ.clear()
        try:
            body = KINDS[kind](runs)
        except TableError as e:
            raise TableError(f"{at}: {e}") from None
        if kind in FROM_BENCH:
            BENCH_FIELDS.update(READ)
        out += [lines[i], ""] + body + [""] + measured(runs) + ["", CLOSE]
        i = end + 1
    return "\n".join(out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true",
                    help="change nothing; exit 1 where a committed table differs")
    ap.add_argument("--root", type=Path, default=Path(__file__).resolve().parent.parent,
                    help="the repository (default: this script's)")
    ap.add_argument("--fields", action="store_true",
                    help="change nothing; print the fields of `stepp bench --json` the tables read")
    args = ap.parse_args(argv)
    args.check |= args.fields
    root = args.root
    stale, tables = [], 0
    try:
        for chapter in sorted((root / "docs/src").rglob("*.md")):
            rel = chapter.relative_to(root).as_posix()
            text = chapter.read_text()
            new = render(root, text, rel)
            tables += sum(1 for line in text.split("\n") if OPEN.match(line))
            if new == text:
                continue
            stale.append(rel)
            if args.check and not args.fields:
                sys.stdout.writelines(difflib.unified_diff(
                    text.splitlines(True), new.splitlines(True), rel, rel + " (generated)"))
            else:
                chapter.write_text(new)
    except TableError as e:
        print(f"bench_tables: {e}", file=sys.stderr)
        return 2
    if args.fields:
        print("\n".join(sorted(BENCH_FIELDS | set(PROVENANCE))))
        return 0
    if args.check and stale:
        print(f"bench_tables: {', '.join(stale)}: tables differ from benches/results "
              "(run python3 scripts/bench_tables.py; change a figure by re-measuring)",
              file=sys.stderr)
        return 1
    verb = "would rewrite" if args.check else "rewrote"
    print(f"bench_tables: {tables} tables; {verb} {len(stale)} chapters"
          + (f" ({', '.join(stale)})" if stale else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
