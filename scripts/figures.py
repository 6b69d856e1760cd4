#!/usr/bin/env python3
"""The figure tables of the docs, written from result files, never typed.

  figures.py collect RUN --variant NAME --out FILE.json   keep what the tables read of a run
  figures.py table FILE.json ...                          print the variants' table (markdown)
  figures.py summary FILE.json ...                        print the README's table of whole runs
  figures.py write DOC FILE.json ...                      put the table between DOC's markers
  figures.py check DOC FILE.json ...                      exit 1 when DOC's table is not the one the files give
  figures.py write-all | check-all                        the same for every doc and its folder in DOCS

`collect` reads RUN/config.json, RUN/eval/metrics.json (gcq eval) and, where they exist,
RUN/metrics.jsonl (training time) and RUN/validity.json (gcq validity). A result file holds one
run; runs of one variant at several seeds become one row, mean ± sd over the seeds. `write`
replaces the lines between `<!-- figures:NAME -->` and `<!-- /figures:NAME -->` (NAME: the
result files' folder name; `readme` gets the summary of whole runs, any other the variants'
table), so the rest of DOC stays as written. Standard library only.
"""
import argparse
import json
import math
import os
import sys

SETS = (("heldout_episodes", "held-out"), ("unseen_worlds", "unseen"))
# Each generated table: the doc it is in and the folder of its result files (repository-relative).
DOCS = (("README.md", "docs/results/readme"), ("docs/cognitive_map.md", "docs/results/readout"),
        ("docs/unknown_actions.md", "docs/results/unknown"))
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def load(path):
    with open(path) as f:
        return json.load(f)


def at(series, h):
    """Step h (1-based) of a per-step series, clipped to its length."""
    return series[min(h, len(series)) - 1]


def rounded(x):
    """Floats to 6 significant digits: the files stay small and diff cleanly."""
    if isinstance(x, float):
        return float(f"{x:.6g}")
    if isinstance(x, list):
        return [rounded(v) for v in x]
    if isinstance(x, dict):
        return {k: rounded(v) for k, v in x.items()}
    return x


def collect(run, variant, out):
    cfg = load(os.path.join(run, "config.json"))
    ev = load(os.path.join(run, "eval", "metrics.json"))
    kept = {"variant": variant, "seed": cfg["train"]["seed"], "steps": cfg["train"]["steps"],
            "spatial": cfg["model"]["spatial"], "patch_shift": cfg["model"]["patch_shift"], "sets": {}}
    log = os.path.join(run, "metrics.jsonl")
    if os.path.exists(log):
        with open(log) as f:
            lines = [json.loads(line) for line in f if line.strip()]
        if lines and "seconds" in lines[-1]:
            kept["train_seconds"] = lines[-1]["seconds"]
    for key, _ in SETS:
        q = ev[key]
        s = {"episodes": q["episodes"], "psnr_r": q["psnr_r"], "psnr_p": q["psnr_p"],
             "psnr_of_mse_p": q["psnr_of_mse_p"], "repeat_psnr_p": q["repeat_last"]["psnr_p"],
             "repeat_psnr_of_mse_p": q["repeat_last"]["psnr_of_mse_p"]}
        for f in ev["frame_metrics"]:
            s[f + "_r"] = q[f + "_r"]
            s[f + "_p"] = q[f + "_p"]
            s["repeat_" + f + "_p"] = q["repeat_last"][f + "_p"]
        if "map" in q:
            for k in ("moves_exact", "stays_exact", "clip_agreement_context", "clip_agreement_prediction"):
                s[k] = q["map"][k]
        if "intended" in q:
            s["intended"] = {k: v for k, v in q["intended"].items() if k.endswith("_p")}
        # The project's feature net under its version's name (gcqnet-v1, gcqnet-v2, ...).
        nets = sorted(k for k in q.get("fd", {}) if k.startswith("gcqnet-"))
        if nets:
            fd = q["fd"][nets[-1]]
            s["fd"] = {k: fd[k] for k in ("horizons", "fd_p", "floor_p")}
            s["fd"]["net"] = nets[-1]
        kept["sets"][key] = s
    if "inferred_actions" in ev:  # trained without actions (data.actions none)
        kept["inferred_actions"] = {key: ev["inferred_actions"][key] for key, _ in SETS}
    validity = os.path.join(run, "validity.json")
    if os.path.exists(validity):
        v = load(validity)
        kept["validity"] = {key: v[key] for key, _ in SETS if key in v}
    plan = os.path.join(run, "plan", "metrics.json")
    if os.path.exists(plan):
        p = load(plan)
        kept["plan"] = {"pairs": p["pairs"]}
        for key in ("training_worlds", "unseen_worlds"):
            kept["plan"][key] = {name: {k: r[k] for k in ("success", "mean_path_ratio")} for name, r in p[key].items()}
    inverse = os.path.join(run, "inverse", "metrics.json")
    if os.path.exists(inverse):
        i = load(inverse)
        kept["inverse"] = {key: i[key]["accuracy"] for key, _ in SETS}
    kept = rounded(kept)
    tmp = out + ".tmp"
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    with open(tmp, "w") as f:
        json.dump(kept, f, indent=1, sort_keys=True)
        f.write("\n")
    os.replace(tmp, out)


def spread(values, scale=1.0, digits=1):
    """'mean' for one value, 'mean ± sd' (sample sd) for several."""
    vals = [scale * v for v in values]
    m = sum(vals) / len(vals)
    if len(vals) == 1:
        return f"{m:.{digits}f}"
    sd = math.sqrt(sum((v - m) ** 2 for v in vals) / (len(vals) - 1))
    return f"{m:.{digits}f} ± {sd:.{digits}f}"


def table(files):
    runs = [load(p) for p in files]
    variants = []
    for r in runs:
        if r["variant"] not in variants:
            variants.append(r["variant"])
    head = ["variant", "seeds", "set", "moves exact", "agent H = 1 / 32 / 128", "goal H = 32 (lowest step)",
            "PSNRp H = 32 (repeat last)"]
    inferred = any("inferred_actions" in r for r in runs)  # a column only where some run inferred its actions
    if inferred:
        head.insert(3, "actions inferred")
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for v in variants:
        group = sorted((r for r in runs if r["variant"] == v), key=lambda r: r["seed"])
        seeds = ", ".join(str(r["seed"]) for r in group)
        for key, label in SETS:
            sets = [r["sets"][key] for r in group]
            moves = spread([s["moves_exact"] for s in sets], 100) + "%" if all("moves_exact" in s for s in sets) else "–"
            agent = " / ".join(spread([at(s["agent_accuracy_p"], h) for s in sets], 100) for h in (1, 32, 128))
            goal = spread([at(s["goal_accuracy_p"], 32) for s in sets], 100) + " (" + \
                spread([min(s["goal_accuracy_p"]) for s in sets], 100) + ")"
            psnr = spread([at(s["psnr_p"], 32) for s in sets]) + " (" + spread([at(s["repeat_psnr_p"], 32) for s in sets]) + ")"
            cells = [v if key == SETS[0][0] else "", seeds if key == SETS[0][0] else "", label,
                     moves, agent + "%", goal + "%", psnr + " dB"]
            if inferred:
                cells.insert(3, spread([r["inferred_actions"][key] for r in group], 100) + "%"
                             if all("inferred_actions" in r for r in group) else "– (given)")
            rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(rows) + "\n"


def pct(v, digits=1):
    """100 v with at most `digits` decimals, trailing zeros dropped: 100, 99.6, 97.25."""
    text = f"{100 * v:.{digits}f}"
    return text.rstrip("0").rstrip(".") if "." in text else text


def summary(files):
    """The README's table: a column per set of each run (its variant names it)."""
    runs = [load(p) for p in files]
    cols = [(r, key, f"{r['variant']}, {label}") for r in runs for key, label in SETS]
    rows = []

    def row(name, cell):
        """cell(run, its set's figures, the set's key) -> the text of one column."""
        rows.append("| " + name + " | " + " | ".join(cell(r, r["sets"][key], key) for r, key, _ in cols) + " |")

    row("PSNRr; agent / goal in context (strict)", lambda r, s, key: f"{s['psnr_r']:.1f} dB; "
        f"{pct(s['agent_accuracy_r'])} / {pct(s['goal_accuracy_r'])}%")
    row("PSNRp at H = 1 / 32 / 128", lambda r, s, key: " / ".join(f"{at(s['psnr_p'], h):.1f}" for h in (1, 32, 128)) + " dB")
    row("PSNR of the MSE at H = 32: model (repeat last frame)",
        lambda r, s, key: f"{at(s['psnr_of_mse_p'], 32):.1f} ({at(s['repeat_psnr_of_mse_p'], 32):.1f}) dB")
    row("agent, strict, at H = 1 / 32 / 128", lambda r, s, key: " / ".join(pct(at(s["agent_accuracy_p"], h)) for h in (1, 32, 128)) + "%")
    row("repeat last frame: agent at H = 1 / 32 / 128",
        lambda r, s, key: " / ".join(pct(at(s["repeat_agent_accuracy_p"], h), 0) for h in (1, 32, 128)) + "%")
    row("goal, strict, at H = 1 / 32 / 128 (lowest step)", lambda r, s, key: " / ".join(
        pct(at(s["goal_accuracy_p"], h)) for h in (1, 32, 128)) + f"% ({pct(min(s['goal_accuracy_p']))}%)")
    row("wall-pixel error, worst step", lambda r, s, key: f"{100 * max(s['wall_error_p']):.3f}%")
    row("moving-module readings that move exactly (moves / stays)",
        lambda r, s, key: f"{pct(s['moves_exact'])} / {pct(s['stays_exact'])}%" if "moves_exact" in s else "–")
    row("single-frame readings equal to the clip's codes, in context / beyond",
        lambda r, s, key: f"{pct(s['clip_agreement_context'])} / {pct(s['clip_agreement_prediction'])}%" if "moves_exact" in s else "–")

    def fd(r, s, key):
        if "fd" not in s:
            return "–"
        f = s["fd"]
        idx = [f["horizons"].index(h) for h in (1, 8, 32) if h in f["horizons"]]
        return (" / ".join(f"{f['fd_p'][i]:.3f}" for i in idx) + f" ({min(f['floor_p']):.2f})"
                + (f" [{f['net']}]" if "net" in f else ""))
    row("FD-gcqnet of predictions at steps 1 / 8 / 32 (real-vs-real floor)", fd)
    row("intended actions: moves judged right by the validity head",
        lambda r, s, key: pct(r["validity"][key]["accuracy"], 2) + "%" if "validity" in r else "–")
    row("intended actions: agent at H = 32 / 128",
        lambda r, s, key: " / ".join(pct(at(s["intended"]["agent_accuracy_p"], h)) for h in (32, 128)) + "%"
        if "intended" in s else "–")
    row("actions recovered by the inverse model", lambda r, s, key: pct(r["inverse"][key]) + "%" if "inverse" in r else "–")

    def plan(r, s, key):
        if "plan" not in r:
            return "–"
        where = "unseen_worlds" if key == "unseen_worlds" else "training_worlds"
        m = r["plan"][where]["model"]
        ratio = f", {m['mean_path_ratio']:.2f}× the shortest path" if m["mean_path_ratio"] else ""
        return f"{m['success']} of {r['plan']['pairs']}{ratio}"
    row("`model` planner: goals reached (training / unseen mazes)", plan)
    row("training: steps, wall seconds (two cores)",
        lambda r, s, key: f"{r['steps']}, {r['train_seconds']:.0f} s" if "train_seconds" in r else "–")
    head = "| | " + " | ".join(c for _, _, c in cols) + " |\n|---|" + "---|" * len(cols) + "\n"
    return head + "\n".join(rows) + "\n"


def markers(files):
    names = {os.path.basename(os.path.dirname(os.path.abspath(p))) for p in files}
    if len(names) != 1:
        sys.exit(f"figures.py: the result files must share one folder, got {sorted(names)}")
    name = names.pop()
    return f"<!-- figures:{name} -->", f"<!-- /figures:{name} -->"


def rewritten(doc, files):
    begin, end = markers(files)
    with open(doc) as f:
        text = f.read()
    if begin not in text or end not in text:
        sys.exit(f"figures.py: {doc} has no '{begin}' ... '{end}' markers")
    a = text.index(begin) + len(begin)
    b = text.index(end)
    render = summary if begin == "<!-- figures:readme -->" else table
    return text[:a] + "\n" + render(files) + text[b:]


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("collect")
    c.add_argument("run")
    c.add_argument("--variant", required=True)
    c.add_argument("--out", required=True)
    for name in ("table", "summary"):
        t = sub.add_parser(name)
        t.add_argument("files", nargs="+")
    for name in ("write", "check"):
        w = sub.add_parser(name)
        w.add_argument("doc")
        w.add_argument("files", nargs="+")
    sub.add_parser("write-all")
    sub.add_parser("check-all")
    a = p.parse_args()
    if a.cmd in ("write-all", "check-all"):
        for doc, folder in DOCS:
            files = sorted(os.path.join(ROOT, folder, f) for f in os.listdir(os.path.join(ROOT, folder)) if f.endswith(".json"))
            update(os.path.join(ROOT, doc), files, a.cmd == "check-all")
        return
    if a.cmd == "collect":
        collect(a.run, a.variant, a.out)
    elif a.cmd in ("table", "summary"):
        sys.stdout.write((table if a.cmd == "table" else summary)(a.files))
    else:
        update(a.doc, a.files, a.cmd == "check")


def update(doc, files, check):
    """Writes DOC's generated table, or (check) exits 1 when it differs from what the files give."""
    text = rewritten(doc, files)
    with open(doc) as f:
        same = f.read() == text
    if check:
        if not same:
            sys.exit(f"figures.py: {doc}'s table is not the one its result files give (run: scripts/figures.py write-all)")
        print(f"figures.py: {doc}: the table is the one its {len(files)} result files give")
        return
    tmp = doc + ".tmp"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, doc)


if __name__ == "__main__":
    main()
