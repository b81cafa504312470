"""`qd run`: the whole job from a preset file, pretrain -> seeds -> evolve (or grow) ->
reevaluate -> league -> render -> report, each stage being the ordinary `qd` command with the
preset's options.

A preset is a TOML file with one table per stage ([pretrain], [seeds], [evolve] or [grow],
[reevaluate], [league], [render]) whose keys are that command's long options
(`total_steps = "5e5"` is `--total-steps 5e5`), plus an optional [tags] table of playstyle
thresholds. A stage whose table is absent is skipped, except that re-evaluation, rendering
and the report always run after the repertoire is made. A [grow] run writes into evolve/,
which then reads like an evolve run; its `init_policy = "pretrain"` stands for the
pipeline's pretrained policy. Bundled presets live in `qd_cli/presets/`; `--show-preset` prints one.

Layout of --out: preset.toml (the preset used), pretrain/, seeds/, evolve/ (with reevaluation.csv
and gifs/), tags.toml when the preset sets tags, and report.html.

`qd run --resume DIR` continues a pipeline from DIR's own preset.toml: a finished pretraining
is kept, an unfinished pretrain or evolve continues from its last checkpoint (`--resume` of
that command, so the result is the uninterrupted one), one that never checkpointed starts
over, and the stages after evolve, which take seconds to minutes, are redone.
"""

from __future__ import annotations

import time
import tomllib
from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from qd_cli.common import OverwriteOption, CliError, console, flags_given, prepare_out_dir

PRESET_DIR = Path(__file__).parent / "presets"
STAGES = ("pretrain", "seeds", "evolve", "grow", "reevaluate", "league", "render")
# Set by the pipeline itself: a preset giving them would fight over the run's layout.
_MANAGED = {"out", "overwrite", "resume", "run_dir", "tags_config"}
# In [evolve] seed_policy, these stand for this pipeline's pretrained policy and its seeds.
PRETRAINED_SEED = "pretrain"
SHAPED_SEEDS = "seeds"


def bundled_presets() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.toml"))


def resolve_preset(name: str) -> Path:
    """A bundled preset name (demo, hour, gpu, thesis) or a path to a TOML file."""
    if (PRESET_DIR / f"{name}.toml").is_file() and not Path(name).suffix:
        return PRESET_DIR / f"{name}.toml"
    path = Path(name)
    if not path.is_file():
        raise CliError(f"no preset {name!r}: give a bundled preset ({', '.join(bundled_presets())}) "
                       f"or the path of a TOML file")
    return path


def load_preset(path: Path) -> dict[str, Any]:
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise CliError(f"preset {path} is not readable TOML: {e}") from None
    unknown = sorted(set(data) - set(STAGES) - {"tags"})
    if unknown:
        raise CliError(f"preset {path}: unknown table(s) {', '.join(unknown)}; valid tables: "
                       f"{', '.join((*STAGES, 'tags'))}")
    if ("evolve" in data) == ("grow" in data):
        raise CliError(f"preset {path} needs exactly one of an [evolve] and a [grow] table "
                       f"(the stage that makes the repertoire)")
    return data


def stage_args(group, stage: str, options: dict[str, Any], preset: Path) -> list[str]:
    """The command line of one stage, checked against that command's options."""
    command = group.commands[stage]
    known = {p.name: p for p in command.params if p.param_type_name == "option"}
    args: list[str] = []
    for key, value in options.items():
        name = key.replace("-", "_")
        if name in _MANAGED or name not in known:
            valid = ", ".join(sorted(n for n in known if n not in _MANAGED))
            raise CliError(f"preset {preset}: [{stage}] {key} is not an option the pipeline "
                           f"passes to `qd {stage}`; valid keys: {valid}")
        flag = "--" + name.replace("_", "-")
        if known[name].is_flag:
            if not isinstance(value, bool):
                raise CliError(f"preset {preset}: [{stage}] {key} must be true or false")
            args += [flag] if value else []
        elif isinstance(value, list):
            for item in value:
                args += [flag, str(item)]
        else:
            args += [flag, str(value)]
    return args


def _check_tags(tags: dict[str, Any], preset: Path) -> None:
    from playstyle_eval.tags import TagConfigError, TagThresholds

    try:
        TagThresholds.from_dict(tags)
    except TagConfigError as e:
        raise CliError(f"preset {preset}: [tags] {e}") from None


def _resumed(stage: str, args: list[str], out: Path) -> tuple[Optional[list[str]], str]:
    """How stage `stage` (planned as `args`) continues in the run directory `out`: its new
    command line (None: keep what is there) and what that means, for the log."""
    from qd_core.repertoire import RUN_STATE_FILE
    from qmix_rl.pretrain import POLICY_FILE, TRAIN_STATE_FILE

    if stage == "pretrain":
        d = out / "pretrain"
        if (d / TRAIN_STATE_FILE).is_file():
            return ["--resume", str(d)], "resumes from its last saved test"
        # learning_curve.png is drawn once, when the run completes.
        if (d / POLICY_FILE).is_file() and (d / "learning_curve.png").is_file():
            return None, "complete, kept"
        return [*args, "--overwrite"], "starts over (it stopped before its first test)"
    if stage == "seeds":
        from qd_core.shaping import SEEDS_FILE

        if (out / "seeds" / SEEDS_FILE).is_file():
            return None, "complete, kept"
        return [*args, "--overwrite"], "starts over (seeds are written when all are trained)"
    if stage == "evolve":
        d = out / "evolve"
        if (d / RUN_STATE_FILE).is_file():
            return ["--resume", str(d)], "resumes from its last checkpoint"
        return [*args, "--overwrite"], "starts over (it stopped before its first checkpoint)"
    if stage == "grow":
        from qd_core.growth import GROW_STATE_FILE

        d = out / "evolve"
        if (d / GROW_STATE_FILE).is_file():
            return ["--resume", str(d)], "resumes after its last finished stage"
        return [*args, "--overwrite"], "starts over (it stopped before it began)"
    if stage in ("reevaluate", "league", "render"):
        return [*args, "--overwrite"], "redone"
    return args, "redone"


class RunOptions:
    """The options of `qd run`: type and help; the defaults are in the signature (each stage's
    settings come from the preset)."""

    preset = Annotated[str, typer.Option(
        help="Bundled preset (demo, hour, gpu, thesis) or a TOML file.")]
    out = Annotated[Optional[Path], typer.Option(
        help="Directory for every stage's files; default runs/<preset name>.")]
    overwrite = OverwriteOption
    show_preset = Annotated[Optional[str], typer.Option(
        help="Print this preset's file (to copy and edit) and exit.")]
    resume = Annotated[Optional[Path], typer.Option(
        help=("Continue the interrupted pipeline in this directory, with its own preset.toml: "
              "finished stages are kept, pretrain and evolve resume from their last checkpoint."))]


def run(
    ctx: typer.Context,
    preset: RunOptions.preset = "demo",
    out: RunOptions.out = None,
    overwrite: RunOptions.overwrite = False,
    show_preset: RunOptions.show_preset = None,
    resume: RunOptions.resume = None,
) -> None:
    """Run the whole job: pretrain -> seeds -> evolve (seeded) -> reevaluate -> league ->
    render -> report; a stage whose table the preset lacks is skipped (evolve, reevaluate,
    render and report always run).

    Example: qd run --preset demo --out runs/demo
    """
    if show_preset is not None:
        typer.echo(resolve_preset(show_preset).read_text(), nl=False)
        return
    group = ctx.find_root().command  # the `qd` group: every stage is one of its commands
    if resume is not None:
        if given := flags_given(ctx, ("preset", "out", "overwrite")):
            raise CliError(f"{given} cannot be given with --resume: the run directory's own "
                           f"preset.toml fixes the pipeline")
        preset_path = Path(resume) / "preset.toml"
        if not preset_path.is_file():
            raise CliError(f"{resume} is not a `qd run` directory (no preset.toml)")
    else:
        preset_path = resolve_preset(preset)
    data = load_preset(preset_path)
    if resume is not None:
        out = Path(resume)
    else:
        out = Path(out) if out is not None else Path("runs") / preset_path.stem
    text = preset_path.read_text()
    plan = _plan(group, data, preset_path, out)
    # Parse every stage's command line now, so a typo in the preset fails before an
    # hour of pretraining rather than after it.
    for stage, args in plan:
        try:
            group.commands[stage].make_context(stage, list(args))
        except typer.TyperException as e:  # click's usage errors
            raise CliError(f"preset {preset_path}: [{stage}] {e.format_message()}") from None
    if data.get("tags"):
        _check_tags(data["tags"], preset_path)
    from smax_runtime.fileio import atomic_write_text

    if resume is None:
        out = prepare_out_dir(out, overwrite)
        atomic_write_text(out / "preset.toml", text)
    if data.get("tags"):
        atomic_write_text(out / "tags.toml", "[tags]\n" + "".join(
            f"{k} = {v!r}\n" for k, v in data["tags"].items()))
    _run_stages(group, plan, out, resume is not None)


def _with_pretrained(refs, data: dict, table: str, pretrained: str, preset_path: Path) -> list:
    """A stage's policy references with the pipeline's own pretrained policy in place of
    PRETRAINED_SEED, which needs a [pretrain] table."""
    refs = [refs] if isinstance(refs, str) else list(refs)
    if PRETRAINED_SEED in refs and "pretrain" not in data:
        raise CliError(f"preset {preset_path}: [{table}] starts from {PRETRAINED_SEED!r} but "
                       f"the preset has no [pretrain] table")
    return [pretrained if s == PRETRAINED_SEED else s for s in refs]


def _plan(group, data: dict, preset_path: Path, out: Path) -> list[tuple[str, list[str]]]:
    """Every stage the preset asks for, in order, with its command line."""
    plan: list[tuple[str, list[str]]] = []
    pretrain_dir, seeds_dir, evolve_dir = out / "pretrain", out / "seeds", out / "evolve"
    pretrained = str(pretrain_dir / "policy.safetensors")
    if "pretrain" in data:
        plan.append(("pretrain", stage_args(group, "pretrain", data["pretrain"], preset_path)
                     + ["--out", str(pretrain_dir)]))
    if "seeds" in data:
        seeds_options = dict(data["seeds"])
        if "init_policy" in seeds_options:
            seeds_options["init_policy"] = _with_pretrained(
                seeds_options["init_policy"], data, "seeds", pretrained, preset_path)[0]
        plan.append(("seeds", stage_args(group, "seeds", seeds_options, preset_path)
                     + ["--out", str(seeds_dir)]))
    if "grow" in data:
        grow = dict(data["grow"])
        if grow.get("init_policy"):
            grow["init_policy"] = _with_pretrained(grow["init_policy"], data, "grow",
                                                   pretrained, preset_path)
        # The growth run directory reads like an evolve one: the later stages take it.
        plan.append(("grow", stage_args(group, "grow", grow, preset_path)
                     + ["--out", str(evolve_dir)]))
    evolve = dict(data.get("evolve", {}))
    seeds = _with_pretrained(evolve.get("seed_policy", []), data, "evolve", pretrained,
                             preset_path)
    if SHAPED_SEEDS in seeds and "seeds" not in data:
        raise CliError(f"preset {preset_path}: [evolve] seeds from {SHAPED_SEEDS!r} but the "
                       f"preset has no [seeds] table")
    evolve["seed_policy"] = [str(seeds_dir) if s == SHAPED_SEEDS else s for s in seeds]
    if "evolve" in data:
        plan.append(("evolve", stage_args(group, "evolve", evolve, preset_path)
                     + ["--out", str(evolve_dir)]))
    tags_args = ["--tags-config", str(out / "tags.toml")] if data.get("tags") else []
    plan.append(("reevaluate", [str(evolve_dir)] + stage_args(
        group, "reevaluate", data.get("reevaluate", {}), preset_path) + tags_args))
    if "league" in data:
        plan.append(("league", [str(evolve_dir)] + stage_args(
            group, "league", data["league"], preset_path)))
    plan.append(("render", [str(evolve_dir)] + stage_args(
        group, "render", data.get("render", {}), preset_path)))
    plan.append(("report", [str(evolve_dir), "--out", str(out / "report.html")]))
    return plan


def _run_stages(group, plan: list[tuple[str, list[str]]], out: Path, resume: bool) -> None:
    """Each stage in turn, as its own command; a resumed pipeline keeps or resumes what
    its stages finished."""
    timings = []
    started = time.perf_counter()
    for i, (stage, args) in enumerate(plan, 1):
        console.rule(f"[bold]stage {i}/{len(plan)}: qd {stage}")
        if resume:
            resumed_args, what = _resumed(stage, args, out)
            console.print(f"resuming the pipeline: this stage {what}")
            if resumed_args is None:
                continue
            args = resumed_args
        console.print("qd " + " ".join([stage, *args]), style="dim")
        t0 = time.perf_counter()
        try:
            code = group.main([stage, *args], prog_name="qd", standalone_mode=False)
        except typer.TyperException as e:  # click's usage errors
            console.print(f"[bold red]error:[/] {e.format_message()}")
            code = 2
        if code == 130:  # Ctrl-C: the stage kept its last checkpoint
            console.print(f"[yellow]interrupted[/] in stage {stage}; continue the pipeline with "
                          f"`qd run --resume {out}`")
            raise typer.Exit(code=code)
        if code not in (None, 0):
            console.print(f"[bold red]stage {stage} failed[/] (exit code {code}); the files of the "
                          f"earlier stages are in {out}")
            raise typer.Exit(code=code)
        timings.append((stage, time.perf_counter() - t0))
    total = time.perf_counter() - started
    console.rule("[bold]done")
    console.print("  ".join(f"{s} {t:.0f} s" for s, t in timings) + f"  total {total:.0f} s")
    console.print(f"open the report: {out / 'report.html'}")
