"""Which extraction rule registers the most pairs: RR (and IR, count) against the per-pair cap and the mutual check.

    python benchmarks/extraction_rule.py CKPT [CKPT ...] --split val [--caps 100 300 1000 all]
        [--max-pairs N] [--set data.KEY=VALUE ...]

Per checkpoint, on one split of its own data config (test-time sampling seeded with its training seed, as
``dmm-align eval`` does), every pair runs encode, coarse and fine once; then each rule extracts its
correspondences from the same fine assignment and the protocol's PnP-RANSAC (50000 iterations) solves the
pose. A rule is a per-pair cap (its N most confident correspondences by the checkpoint's ranking, or ``all``)
with the mutual check off or on (each point kept for its surest pixel only, per patch pair). The rule is
chosen on the synthetic validation paths (``--split val``), never on the pairs it is then reported on; on
redkitchen val and test are the same frames, so ``--split test`` there is a report, not a choice.

Per rule: mean IR, correspondences per pair, FMR and RR, and RR's paired difference to the checkpoint's own
rule with a 95 % bootstrap interval over pairs (checkpoints of one dataset and preset pooled, each resampled
within itself). Appends one record per checkpoint and split to ``benchmarks/results/extraction_rule.json``
(replacing one of the same checkpoint and split) and rewrites ``extraction_rule.md``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402
    ROOT, add_allow_dirty, append_record, machine_info, markdown_table, require_committed_code,
)
from refinement_effect import _pair_rows, paired_difference  # noqa: E402

from dmm_align.metrics.registration import THRESHOLD_PRESETS  # noqa: E402
from dmm_align.tasks import load_model_from_checkpoint  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "extraction_rule"
FMR_RATIO = THRESHOLD_PRESETS["matr"].fmr_ratio  # a pair counts for FMR when its IR is at least this


def rule_name(cap: int | None, mutual: bool) -> str:
    """``top300``, ``all+mutual``, ..."""
    return f"{'all' if cap is None else f'top{cap}'}{'+mutual' if mutual else ''}"


def rule_override(cap: int | None, mutual: bool) -> dict[str, Any]:
    """The ``model_override`` of a rule."""
    return {"extraction": {"max_correspondences": cap, "mutual": mutual}}


def measure(ckpt: Path, rules: list[tuple[int | None, bool]], split: str, max_pairs: int | None,
            ransac_iterations: int, data_overrides: list[str]) -> dict[str, Any]:
    """Every rule on the checkpoint's ``split`` pairs: per rule, per pair IR, count and RR."""
    base = load_model_from_checkpoint(ckpt)
    built = {rule_name(*rule): load_model_from_checkpoint(ckpt, model_override=rule_override(*rule)) for rule in rules}
    cfg = OmegaConf.create(base.run_config)
    if data_overrides:
        cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist(data_overrides))
    cfg.data.max_pairs[split] = max_pairs  # None: every pair of the split
    L.seed_everything(int(cfg.get("seed", 0)), workers=True, verbose=False)
    datamodule = instantiate(cfg.data, _convert_="partial")
    loader = datamodule.val_dataloader() if split == "val" else datamodule.test_dataloader()
    thresholds = THRESHOLD_PRESETS["matr"]
    pairs: dict[str, list[dict[str, Any]]] = {name: [] for name in built}
    started = time.perf_counter()
    with torch.no_grad():
        for batch in loader:
            feats = base.encode(batch)
            assignment = base.fine(batch, feats, base.coarse(batch, feats))
            for name, model in built.items():
                corr = model.close_loop(batch, feats, assignment, training=False)[-1].hinge.correspondences
                for row in _pair_rows(model, batch, corr, ransac_iterations, thresholds):
                    row.pop("_corr", None)
                    pairs[name].append(row)
    stored = base.run_config.get("model", {}).get("extraction", {})
    return {
        "checkpoint": str(ckpt),
        "dataset": str(cfg.data.get("name", "")),
        "preset": base.preset_name,
        "seed": cfg.get("seed"),
        "split": split,
        "own_rule": rule_name(stored.get("max_correspondences"), bool(stored.get("mutual", False))),
        "num_pairs": len(next(iter(pairs.values()))),
        "rules": {name: {"override": rule_override(*rule), "pairs": pairs[name]}
                  for name, rule in zip(built, rules)},
        "ransac_iterations": ransac_iterations,
        "seconds": time.perf_counter() - started,
        "machine": machine_info(),
    }


def summarize(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (dataset, preset, split, rule): means over the pooled pairs, RR's difference to the reference
    rule (the checkpoints' own rule when it was measured, else the first) with its interval."""
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for record in records:
        groups.setdefault((record["dataset"], record["preset"], record["split"]), []).append(record)
    rows = []
    for (dataset, preset, split), members in groups.items():
        names = [name for name in members[0]["rules"] if all(name in m["rules"] for m in members)]
        own = members[0]["own_rule"]
        reference = own if own in names else names[0]
        for name in names:
            values = {metric: np.concatenate([[p[metric] for p in m["rules"][name]["pairs"]] for m in members])
                      for metric in ("IR", "count", "RR")}
            # (a, b) = (the reference rule, this rule): the difference is this rule's RR minus the reference's
            sides = [(np.array([p["RR"] for p in m["rules"][reference]["pairs"]], dtype=float),
                      np.array([p["RR"] for p in m["rules"][name]["pairs"]], dtype=float)) for m in members]
            diff = paired_difference(sides) if name != reference else None
            rows.append({
                "dataset": dataset, "preset": preset, "split": split, "rule": name, "reference": reference,
                "seeds": sorted({m["seed"] for m in members}), "pairs": int(values["RR"].size),
                "IR": float(values["IR"].mean()), "count": float(values["count"].mean()),
                "FMR": float((values["IR"] >= FMR_RATIO).mean()), "RR": float(values["RR"].mean()),
                "RR_diff": diff,
            })
    return rows


def _interval(diff: dict[str, float | None] | None) -> str:
    if diff is None:
        return "(reference)"
    if diff["delta"] is None:
        return "-"
    return f"{100 * diff['delta']:+.1f} [{100 * diff['low']:+.1f}, {100 * diff['high']:+.1f}]"


def write_markdown(records: list[dict[str, Any]], path: Path) -> None:
    lines = ["# Extraction rule: RR against the per-pair cap and the mutual check", "",
             "Generated by `benchmarks/extraction_rule.py` from `extraction_rule.json`; do not edit. The same fine "
             "assignment per pair, each rule's correspondences to the protocol's PnP-RANSAC. IR, FMR, RR in %; "
             "the RR difference is paired, to the checkpoints' own rule, with a 95 % bootstrap interval over pairs.",
             ""]
    rows = summarize(records)
    for key in dict.fromkeys((r["dataset"], r["preset"], r["split"]) for r in rows):
        group = [r for r in rows if (r["dataset"], r["preset"], r["split"]) == key]
        members = [m for m in records if (m["dataset"], m["preset"], m["split"]) == key]
        lines += [f"## {key[0]} `{key[1]}`, {key[2]} split", "",
                  f"Seeds {', '.join(str(s) for s in group[0]['seeds'])}, {group[0]['pairs']} pairs pooled; commits "
                  f"{', '.join(sorted({m['git_commit'] for m in members}))}; "
                  f"{members[0]['machine']}; `{members[0]['command']}`.", ""]
        table = [[f"`{r['rule']}`", f"{100 * r['IR']:.1f}", f"{r['count']:.0f}", f"{100 * r['FMR']:.1f}",
                  f"{100 * r['RR']:.1f}", _interval(r["RR_diff"])] for r in group]
        lines += [markdown_table(["rule", "IR", "corr. per pair", "FMR", "RR", "RR vs own rule"], table), ""]
    path.write_text("\n".join(lines))


def parse_cap(text: str) -> int | None:
    if text == "all":
        return None
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: a cap is a positive count or 'all'")
    return int(text)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoints", nargs="+", type=Path)
    parser.add_argument("--split", choices=("val", "test"), default="val",
                        help="val to choose a rule (synthetic: other camera paths), test to report one")
    parser.add_argument("--caps", nargs="+", type=parse_cap, default=[100, 300, 1000, None],
                        help="per-pair caps to try ('all': no cap)")
    parser.add_argument("--mutual", nargs="+", choices=("off", "on"), default=["off", "on"])
    parser.add_argument("--max-pairs", type=int, default=None, help="pairs per checkpoint (default: all)")
    parser.add_argument("--ransac-iterations", type=int, default=50000)
    parser.add_argument("--set", dest="overrides", nargs="*", default=[], metavar="KEY=VALUE",
                        help="overrides of the stored run config, e.g. data.raw_root=/path (data only)")
    parser.add_argument("--out", type=Path, default=RESULTS.parent, help="where extraction_rule.{json,md} go")
    add_allow_dirty(parser, "--out DIR")
    args = parser.parse_args(argv)
    out = args.out / RESULTS.name
    commit = require_committed_code(args.allow_dirty, [out.with_suffix(".json"), out.with_suffix(".md")], "--out DIR")
    for override in args.overrides:
        if not override.startswith("data.") or "=" not in override:
            parser.error(f"--set {override!r}: expected data.KEY=VALUE")
    rules = [(cap, mutual == "on") for mutual in args.mutual for cap in args.caps]
    command = "python benchmarks/extraction_rule.py " + " ".join(sys.argv[1:] if argv is None else argv)
    records: list[dict[str, Any]] = []
    for ckpt in args.checkpoints:
        if not ckpt.is_file():
            parser.error(f"{ckpt}: no such checkpoint")
        record = {**measure(ckpt, rules, args.split, args.max_pairs, args.ransac_iterations, args.overrides),
                  "git_commit": commit, "command": command}
        records = append_record(out.with_suffix(".json"), record,
                                replaces=lambda r, path=str(ckpt): r["checkpoint"] == path and r["split"] == args.split)
        print(f"{ckpt}: {record['num_pairs']} {args.split} pairs, {len(rules)} rules in {record['seconds']:.0f} s")
    write_markdown(records, out.with_suffix(".md"))
    print((out.with_suffix(".md")).read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
