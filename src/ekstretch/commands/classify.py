"""``ekstretch classify``: conformation of every recorded molecule of a stretch run, by the
shipped model learned from the twin's ground truth (see docs/analysis.md, Conformations)."""

from __future__ import annotations

import json
import time

import click


@click.command()
@click.argument("run_dir", type=click.Path(file_okay=False, exists=True))
@click.option("--json", "as_json", is_flag=True, help="Print the result as JSON.")
@click.option("--fraction", type=click.FloatRange(0, 1, min_open=True), default=0.5,
              show_default=True,
              help="A molecule's conformation is the label where its extension first reaches "
                   "this fraction of the final one.")
@click.option("--model", "model_path", type=click.Path(dir_okay=False, exists=True),
              default=None, help="A model .npz (with its .json card) instead of the shipped one.")
def classify(run_dir, as_json, fraction, model_path) -> None:
    """Label each molecule (and each frame) of RUN_DIR as dumbbell, half-dumbbell, extended,
    folded, kinked or coiled, with probabilities; writes molecules/mol_N/conformations.parquet
    and RUN_DIR/conformations.parquet. On a twin run (which records its true chains) also
    reports the accuracy against the truth."""
    from ekstretch.conformations.apply import ClassifyError, classify_run, summary_dict
    from ekstretch.conformations.model import ModelError, load_model

    t0 = time.perf_counter()
    try:
        model = load_model(model_path)
    except ModelError as exc:
        raise click.ClickException(str(exc)) from None
    try:
        labels = classify_run(run_dir, model, fraction)
    except ClassifyError as exc:
        raise click.ClickException(str(exc)) from None
    out = summary_dict(labels, model)
    out["wall_s"] = time.perf_counter() - t0
    if as_json:
        click.echo(json.dumps(out, indent=2, sort_keys=True))
        return
    for w in out["warnings"]:
        click.echo(f"warning: {w}", err=True)
    counts = ", ".join(f"{k} {v}" for k, v in sorted(out["conformation_counts"].items()))
    click.echo(f"{out['molecules_labelled']} molecules ({out['frames_labelled']} frames) "
               f"labelled in {out['wall_s']:.1f} s: {counts or 'none'}")
    if out["truth"]:
        click.echo(f"against the twin's truth: accuracy {out['accuracy']:.1%} of frames "
                   f"(coarse {out['accuracy_coarse']:.1%}; rules {out['rules_accuracy']:.1%}), "
                   f"molecules {out['accuracy_molecules']:.1%}")
    click.echo(f"wrote {run_dir}/conformations.parquet and molecules/mol_*/conformations.parquet")
