"""The paper's Table 2 on the built-in world: R2, SRCC, PLCC of SPA-NET and the IQA baselines.

    nice -n 5 .venv/bin/python benchmarks/table2.py --out runs/table2

One world, one detector, one label file, one split (`dqi train`'s default: 0.6 / 0.2 / 0.2 by frame id, seed 0)
and one training recipe for every model; only the architecture changes. Steps (each skipped when its
output is complete, and the commands that can resume pick up a killed run, so rerunning continues):

1. `dqi.synth.generate`: N synthetic scenes at a reduced size (default 400 at 621x188, the size the
   default detector was trained at);
2. `dqi detect --detector default`, 3. `dqi label`;
4. per model `dqi train` (same epochs, batch, learning-rate schedule, seed, image size) and `dqi eval`
   (the best-SRCC checkpoint, chosen on the validation frames, scored on the test frames);
5. the markdown table, printed and written to OUT/table2.md (with OUT/table2.csv, OUT/timings.csv).

Not a `bench_*` script: `make bench` does not run it (it takes about half an hour on a 2-core CPU).
"""

from __future__ import annotations

import argparse
import json
import platform
import shlex
import sys
import time
from pathlib import Path

import yaml

# (row name, run folder, `dqi train` model flags, extra model overrides) -- the models of the paper's Table 2.
MODELS = (
    ("SPA-NET (small)", "spanet_small", ["--model", "spanet", "--preset", "small"], {}),
    ("SPA-NET (paper-shaped)", "spanet_paper", ["--model", "spanet", "--preset", "paper"], {"paper": True}),
    ("ViT (small, = SPA-NET small without superpixels)", "vit_small", ["--model", "vit", "--preset", "small"], {}),
    ("HyperIQA", "hyperiqa", ["--model", "hyperiqa"], {}),
    ("DBCNN", "dbcnn", ["--model", "dbcnn"], {}),
    ("TReS", "tres", ["--model", "tres"], {}),
)


def _cli(argv: list[str], log: Path) -> float:
    """Run one dqi command in this process; log its command line; returns its wall time. Fails loudly."""
    from dqi.cli import main

    line = "dqi " + " ".join(shlex.quote(a) for a in argv)
    print(f"[table2] {line}", flush=True)
    with open(log, "a", encoding="utf-8") as handle:
        handle.write(line + "\n")
    start = time.perf_counter()
    code = main(argv)
    if code != 0:
        raise SystemExit(f"[table2] failed with exit status {code}: {line}")
    return time.perf_counter() - start


def _paper_overrides(image_size: int) -> dict:
    """The paper preset at a reduced input: its 32-px patches while that leaves at least 4x4 tokens, else 16 px."""
    return {} if image_size // 32 >= 4 else {"patch_size": 16}


def run(args: argparse.Namespace) -> int:
    from dqi.synth import generate

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log, timings = out / "commands.txt", []
    world, detections, labels = out / "world", out / "detections.json", out / "labels.parquet"
    width, height = (int(v) for v in args.size.lower().split("x"))

    start = time.perf_counter()
    generate(world, args.scenes, args.seed, size=(width, height), workers=args.workers)
    timings.append(("synth", time.perf_counter() - start))
    dataset = f"kitti:{world}"
    if not detections.is_file():
        timings.append(("detect", _cli(["detect", "--dataset", dataset, "--detector", args.detector, "--out",
                                        str(detections), "--batch-size", "8", "--device", "cpu"], log)))
    if not labels.is_file():
        timings.append(("label", _cli(["label", "--dataset", dataset, "--detections", str(detections), "--out",
                                       str(labels), "--workers", str(args.workers), "--no-progress"], log)))
    if args.data_only:
        return 0
    wanted = set(args.models.split(",")) if args.models else {folder for _, folder, _, _ in MODELS}
    unknown = wanted - {folder for _, folder, _, _ in MODELS}
    if unknown:
        raise SystemExit(f"unknown --models {sorted(unknown)}; known: {', '.join(f for _, f, _, _ in MODELS)}")
    recipe = ["--epochs", str(args.epochs), "--batch-size", str(args.batch_size), "--lr", str(args.lr),
              "--lr-min", str(args.lr_min), "--seed", str(args.seed), "--loader-workers", str(args.loader_workers),
              "--device", "cpu", "--image-size", str(args.image_size)]
    for _, folder, model, extra in MODELS:
        if folder not in wanted:
            continue
        run_dir = out / "runs" / folder
        if not (run_dir / "summary.json").is_file():
            train = ["train", "--labels", str(labels), *model, *recipe, "--out", str(run_dir)]
            overrides = _paper_overrides(args.image_size) if extra.get("paper") else {}
            if extra.get("paper"):
                train += ["--n-superpixels", str(args.paper_superpixels)]
            if overrides:
                config = out / "configs" / f"{folder}.yaml"
                config.parent.mkdir(exist_ok=True)
                config.write_text(yaml.safe_dump({"overrides": overrides}), encoding="utf-8")
                train += ["--config", str(config)]
            timings.append((f"train {folder}", _cli(train, log)))
        if not (run_dir / "eval.json").is_file():
            timings.append((f"eval {folder}", _cli(["eval", "--run", str(run_dir), "--labels", str(labels),
                                                    "--loader-workers", "0", "--device", "cpu"], log)))
    with open(out / "timings.csv", "a", encoding="utf-8") as handle:
        for name, seconds in timings:
            handle.write(f"{name},{seconds:.1f}\n")
    table = results_table(out)
    (out / "table2.md").write_text(table + "\n", encoding="utf-8")
    print(table)
    return 0


def results_table(out: Path) -> str:
    """Markdown table of every finished run under OUT/runs (the rows of MODELS, in order); writes table2.csv."""
    import pandas as pd

    rows = []
    for name, folder, _, _ in MODELS:
        run_dir = out / "runs" / folder
        if not (run_dir / "eval.json").is_file():
            continue
        result = json.loads((run_dir / "eval.json").read_text())
        summary = json.loads((run_dir / "summary.json").read_text())
        model = yaml.safe_load((run_dir / "config.yaml").read_text())["model"]
        prep = model["preprocess"]
        shape = f"{prep['image_size']} px"
        if "patch_size" in model:
            shape += f", patch {model['patch_size']}, dim {model['dim']} x {model['depth']}"
        if prep.get("n_superpixels"):
            shape += f", {prep['n_superpixels']} superpixels"
        metrics = result["metrics"]
        rows.append({"model": name, "input / shape": shape, "parameters (M)": round(result["parameters"] / 1e6, 2),
                     "R2": metrics["r2"], "SRCC": metrics["srcc"], "PLCC": metrics["plcc"], "KRCC": metrics["krcc"],
                     "RMSE": metrics["rmse"], "best epoch": f"{result['epoch']}/{summary['epochs']}",
                     "train min": summary["seconds_this_session"] / 60, "val frames": result["n"]})
    if not rows:
        return "(no finished runs)"
    frame = pd.DataFrame(rows)
    frame.to_csv(out / "table2.csv", index=False)
    lines = ["| " + " | ".join(frame.columns) + " |", "|" + "---|" * len(frame.columns)]
    for row in frame.itertuples(index=False):
        cells = [f"{v:.3f}" if isinstance(v, float) and k in ("R2", "SRCC", "PLCC", "KRCC") else
                 f"{v:.2f}" if isinstance(v, float) else str(v) for k, v in zip(frame.columns, row)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/table2")
    parser.add_argument("--scenes", type=int, default=400)
    parser.add_argument("--size", default="621x188", help="scene size WxH")
    parser.add_argument("--seed", type=int, default=0, help="world seed and training seed")
    parser.add_argument("--detector", default="default")
    parser.add_argument("--epochs", type=int, default=4)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--lr", type=float, default=5e-4)
    parser.add_argument("--lr-min", type=float, default=1e-5)
    parser.add_argument("--image-size", type=int, default=96, help="input side of every model (a multiple of 32)")
    parser.add_argument("--paper-superpixels", type=int, default=500)
    parser.add_argument("--workers", type=int, default=2, help="processes for synth and labelling")
    parser.add_argument("--loader-workers", type=int, default=1, help="DataLoader workers of training")
    parser.add_argument("--models", default="", help="comma list of run folders (default: all)")
    parser.add_argument("--data-only", action="store_true", help="stop after the labels")
    parser.add_argument("--table-only", action="store_true", help="print the table of the finished runs")
    args = parser.parse_args(argv)
    if args.table_only:
        print(results_table(Path(args.out)))
        return 0
    print(f"[table2] {platform.machine()} {platform.processor() or ''}, python {sys.version.split()[0]}", flush=True)
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
