"""The ``affviz`` command: ``serve``, ``info``, ``eval``, ``predict``, ``highlight-search``, ``models``, ``train``,
``build-demo``, ``journal``, ``bench``, ``simulate``."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from affviz.core.errors import AffvizError


def _cmd_info(args: argparse.Namespace) -> int:
    from affviz.formats import open_dataset
    from affviz.formats.summary import describe, format_summary

    ds = open_dataset(args.path, format=args.format)
    if args.tasks:
        print("task\tsplit\tsample\taffordance\tquery")
        for t in ds.tasks():
            query = t.question or (str(t.image.path) if t.image is not None else "")
            print(f"{t.id}\t{t.split}\t{t.sample_id}\t{t.affordance}\t{query}")
        return 0
    progress = None
    if len(ds) > 200 and not args.json:
        from tqdm import tqdm

        progress = lambda it: tqdm(it, desc="reading samples", unit="sample", file=sys.stderr)  # noqa: E731
    info = describe(ds, progress=progress)
    print(json.dumps(info, indent=2, default=str) if args.json else format_summary(info))
    return 0


def _cmd_journal(args: argparse.Namespace) -> int:
    import time

    from affviz.formats import open_dataset

    ds = open_dataset(args.path, format=args.format)
    if args.move_aside:
        moved = ds.move_journal_aside()
        print(f"affviz: moved the journal aside to {moved}" if moved else "affviz: there is no journal to move")
        return 0
    if args.flush:
        waiting = len(ds.unsaved)
        ds.flush()   # raises (naming the file) what cannot be written: those edits stay pending
        print(f"affviz: wrote {waiting} pending channel(s) into the dataset files" if waiting else
              "affviz: nothing pending: the files hold every journaled edit")
        return 0
    if args.drop_pending is not None:
        dropped = ds.drop_pending(args.drop_pending or None)
        print(f"affviz: set {len(dropped)} pending edit(s) aside: {', '.join(f'#{i}' for i in dropped) or 'none'} "
              "(kept in the journal; `Dataset.revert(ID, to=\"after\")` brings one back)")
        return 0
    for p in ds.problems:
        if p.file and "journal" in p.file:
            print(f"affviz: {p}", file=sys.stderr)
    edits = ds.history(args.sample)
    print("edit\ttime\tstatus\tsample\taffordance\tauthor\ttool\tnote")
    for e in edits:
        when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(e.time))
        print(f"#{e.id}\t{when}\t{e.status}\t{e.sample_id}\t{e.affordance}\t{e.author or ''}\t{e.tool or ''}\t"
              f"{e.note or ''}")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from affviz.benchmarks import run

    return run(["--list"] if args.list else args.names, as_json=args.json, quick=args.quick)


def _open_models(specs: list[str], args: argparse.Namespace) -> list:
    """The models of repeated ``--model`` options, with labels made unique for the table; the model options
    (``--text-encoder``, ``--clip``, ``--prompts``) go to the models that take them."""
    from affviz.models.registry import open_model, unique_label

    models: list = []
    for spec in specs:
        m = open_model(spec, options=_model_options(args))
        m.name = unique_label(m.name, {o.name for o in models})
        models.append(m)
    return models


def _write_json(target: str, payload) -> None:
    text = json.dumps(payload, indent=2, default=float)
    if target == "-":
        print(text)
    else:
        from affviz.store.atomic import write_bytes

        write_bytes(Path(target), text.encode())
        print(f"affviz: wrote {target}", file=sys.stderr)


def _image_set(path: Path) -> Path:
    """The 2D set of a dataset folder: the folder itself, or its ``2d/`` member (the demo keeps its images there)."""
    return path / "2d" if (path / "2d").is_dir() else path


def _cmd_eval_2d(args: argparse.Namespace) -> int:
    from affviz.evaluation2d import evaluate_2d, format_2d_tables, table_records_2d
    from affviz.evaluation import write_csv
    from affviz.formats import open_dataset

    ds = open_dataset(_image_set(args.path), format=args.format)
    if len(ds) and not ds[0].is_image:
        raise AffvizError("--task 2d evaluates images, and this dataset holds 3D objects", file=args.path,
                          fix="give a UMD or IIT-AFF folder, or a folder with a 2d/ set (the demo: static/demo)")
    models = _open_models(args.model, args)

    def predictor(model):
        return lambda sample, task: model.predict(sample, task.question)

    results = [evaluate_2d(ds, predictor(m), split=args.split, model=m.name, progress=True) for m in models]
    if args.json != "-":
        print(format_2d_tables(results))
    if args.json:
        _write_json(args.json, [r.as_dict() for r in results])
    if args.csv:
        write_csv(args.csv, table_records_2d(results))
        print(f"affviz: wrote {args.csv}", file=sys.stderr)
    return 0


def _cmd_eval_settings(args: argparse.Namespace) -> int:
    """``--settings``: every model on each setting of a PIAD / PIADv2 folder, one table in QueryMe's Table 1 layout;
    a ``{setting}`` in a spec is replaced per setting, and a setting's models are opened only when it runs."""
    from affviz.evaluation import (check_setting_specs, choose_settings, dataset_settings, evaluate_settings,
                                   setting_label, setting_spec, write_csv)
    from affviz.models.registry import open_model, unique_label

    for option, given in (("--noise-sweep", args.noise_sweep is not None), ("--by", bool(args.by))):
        if given:
            raise AffvizError(f"--settings prints one table per dataset: it does not take {option}",
                              fix=f"run {option} on one setting: PATH/Data/<setting> (or drop --settings)")
    fmt, found = dataset_settings(args.path, format=args.format)
    settings = choose_settings(found, _comma_list(args.settings), root=args.path)
    check_setting_specs(args.model, settings)
    labels: list[str] = []

    def models_of(setting: str) -> dict:
        models = {}
        for i, spec in enumerate(args.model):
            m = open_model(setting_spec(spec, setting), options=_model_options(args))
            if i == len(labels):   # the rows are named once, on the first setting
                labels.append(unique_label(setting_label(spec) or m.name, set(labels)))
            models[labels[i]] = m
        return models

    table = evaluate_settings(args.path, models_of, settings=settings, split=args.split or "test", votes=args.votes,
                              format=fmt)
    if args.json != "-":
        print(table.format(markdown=args.markdown))
    if args.json:
        _write_json(args.json, table.as_dict())
    if args.csv:
        write_csv(args.csv, table.records())
        print(f"affviz: wrote {args.csv}", file=sys.stderr)
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    if args.settings is not None and args.task != "grounding":
        raise AffvizError(f"--settings evaluates 3D grounding on a PIAD / PIADv2 folder, not --task {args.task}",
                          fix="drop --settings")
    _check_ray_options(args)
    if args.ray is not None and (args.settings is not None or args.noise_sweep is not None or args.task == "2d"):
        raise AffvizError("--ray runs eval's plain 3D table and predict; not --settings, --noise-sweep or --task 2d",
                          fix="drop --ray for these, or run `affviz predict --ray` and evaluate the folder it writes")
    if args.settings is not None:
        return _cmd_eval_settings(args)
    if args.markdown:
        raise AffvizError("--markdown prints the --settings table", fix="add --settings, or drop --markdown")
    if args.task == "2d":
        return _cmd_eval_2d(args)
    from affviz.evaluation import (NOISE_RHOS, cli_batch_size, evaluate, format_tables, has_placeholder, noise_sweep,
                                   protocol_seeds, table_records, write_csv)
    from affviz.formats import open_dataset

    for spec in args.model:
        if has_placeholder(spec):
            raise AffvizError(f"--model {spec}: {{setting}} stands for each setting of --settings",
                              fix="add --settings (PIAD / PIADv2 folders), or write the file's own path")
    ds = open_dataset(args.path, format=args.format)
    by = [b for b in args.by.split(",") if b] if args.by else []
    for b in by:
        if b not in ("class", "affordance"):
            raise AffvizError(f"--by {b!r}: give class, affordance or class,affordance")
    seeds = protocol_seeds(ds.format, votes=args.votes)
    models = _open_models(args.model, args)
    quiet_stdout = args.json == "-"
    if args.noise_sweep is not None:
        rhos = tuple(float(x) for x in args.noise_sweep.split(",")) if args.noise_sweep else None
        sweep = noise_sweep(ds, models, split=args.split, seeds=seeds, offset=args.noise_offset,
                            rhos=rhos or NOISE_RHOS, batch_size=cli_batch_size(args))
        plot = sweep.plot(args.plot)
        if not quiet_stdout:
            print(sweep.format())
        print(f"affviz: wrote {plot}", file=sys.stderr)
        if args.json:
            _write_json(args.json, {"rhos": list(sweep.rhos), "offset": sweep.offset, "seeds": list(seeds),
                                    "split": args.split, "records": sweep.records()})
        if args.csv:
            write_csv(args.csv, sweep.records())
        return 0
    if args.ray is not None:
        results = _evaluate_on_ray(ds, models, args, seeds)
    else:
        results = [evaluate(ds, m, split=args.split, seeds=seeds, batch_size=cli_batch_size(args)) for m in models]
    if not quiet_stdout:
        print(format_tables(results, by=by))
    if args.json:
        _write_json(args.json, [r.as_dict() for r in results])
    if args.csv:
        write_csv(args.csv, table_records(results, by=by or ["class", "affordance"]))
        print(f"affviz: wrote {args.csv}", file=sys.stderr)
    return 0


def _evaluate_on_ray(ds, models: list, args: argparse.Namespace, seeds) -> list:
    """``eval --ray``: each model's tasks on the cluster (affviz.cluster), one after the other; each answer is kept in a
    resume folder until every model is done, so the same command run again after a stop goes on from there."""
    from affviz.cluster import RayRunner, connect, disconnect, resume_folder
    from affviz.evaluation import cli_batch_size, evaluate

    owns = connect(args.ray, workers=args.workers)
    try:
        results, runners = [], []
        for spec, m in zip(args.model, models):
            folder, key = resume_folder(spec, args.path, format=ds.format, setting=None, seeds=seeds,
                                        options=_model_options(args))
            with RayRunner(args.ray, spec=spec, root=args.path, format=ds.format, batch_size=cli_batch_size(args),
                           workers=args.workers, options=_model_options(args), resume=folder,
                           resume_key=key) as runner:
                results.append(evaluate(ds, m, split=args.split, seeds=seeds, batch_size=cli_batch_size(args),
                                        runner=runner))
            runners.append(runner)
        for r in runners:
            r.clear_resume()
        return results
    finally:
        if owns:
            disconnect()


def _cmd_predict(args: argparse.Namespace) -> int:
    from affviz.evaluation import cli_batch_size, protocol_seeds, save_predictions
    from affviz.formats import open_dataset

    _check_ray_options(args)
    ds = open_dataset(args.path, format=args.format)
    [model] = _open_models([args.model], args)
    seeds = protocol_seeds(ds.format, votes=args.votes)
    if args.ray is not None:
        from affviz.cluster import RayRunner

        with RayRunner(args.ray, spec=args.model, root=args.path, format=ds.format, batch_size=cli_batch_size(args),
                       workers=args.workers, options=_model_options(args)) as runner:
            m = save_predictions(ds, model, args.out, spec=args.model, split=args.split, seeds=seeds,
                                 overwrite=args.overwrite, batch_size=cli_batch_size(args), runner=runner)
    else:
        m = save_predictions(ds, model, args.out, spec=args.model, split=args.split, seeds=seeds,
                             overwrite=args.overwrite, batch_size=cli_batch_size(args))
    print(f"affviz: wrote {m['tasks']} predictions of {model.name} to {args.out}"
          + (f" ({len(m['skipped'])} tasks skipped, e.g. {m['skipped'][0]['task']}: {m['skipped'][0]['reason']})"
             if m["skipped"] else ""))
    return 0


def _comma_list(text: str) -> list[str]:
    return [v.strip() for v in text.split(",") if v.strip()]


def _cmd_highlight_search(args: argparse.Namespace) -> int:
    from affviz.formats import open_dataset
    from affviz.highlight_search import highlight_search
    from affviz.models.registry import open_model

    grid = {k: _comma_list(getattr(args, k)) for k in ("lr", "depth", "augs", "views", "strategy")}
    try:
        seeds = [int(s) for s in _comma_list(args.seeds)]
    except ValueError:
        raise AffvizError(f"bad --seeds {args.seeds!r}", fix="a comma list of integers, e.g. 0 or 0,1,2") from None
    if args.steps is not None and args.steps < 1:
        raise AffvizError(f"--steps must be at least 1, got {args.steps}")
    from affviz.highlight_search import grid_configs, search_tasks

    grid_configs(grid)     # a bad grid, or a split without tasks, is refused before the CLIP is loaded
    ds = open_dataset(args.path, format=args.format)
    search_tasks(ds, args.split, affordance=args.affordance, object_class=args.object_class)
    model = open_model(args.model, options=_model_options(args))
    res = highlight_search(ds, model, grid, split=args.split, seeds=seeds, out=args.out, steps=args.steps,
                           affordance=args.affordance, object_class=args.object_class, spec=args.model,
                           options=_model_options(args))
    print(f"affviz: {res.ran} run(s) made, {res.reused} reused from {args.out} ({len(res.runs)}/{res.total} done)",
          file=sys.stderr)
    print(json.dumps(res.as_dict(), indent=2, default=float) if args.json else res.format())
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from affviz.models.training import main as train_main

    rest = args.args[1:] if args.args[:1] == ["--"] else args.args
    if rest[:1] and rest[0] in ("maal", "where2act-critic"):   # actionability models train on interactions
        from affviz.articulated.training import main as train_actionability_main

        return train_actionability_main(rest)
    if rest[:1] == ["default-2d"]:                               # 2D models train on images
        from affviz.models.default_2d import main as train_default_2d_main

        return train_default_2d_main(rest[1:])
    if rest[:1] == ["queryme"]:                                  # trains on (image, object) pairs
        from affviz.models.queryme_training import main as train_queryme_main

        return train_queryme_main(rest[1:])
    if rest[:1] == ["iagnet-2d"]:
        from affviz.models.iagnet2d import main as train_iagnet_2d_main

        return train_iagnet_2d_main(rest[1:])
    return train_main(rest)


def _cmd_build_demo(args: argparse.Namespace) -> int:
    from affviz.demo.build import build_demo

    if args.add_depth is not None:     # only the depth beside each image of a built demo
        from affviz.demo.build import add_depth

        print(json.dumps(add_depth(args.add_depth), indent=2))
        return 0
    if args.source is None or args.out is None:
        raise AffvizError("build-demo needs --source and --out (or --add-depth DEMO_FOLDER)",
                          fix="affviz build-demo --source SRC --out static/demo")
    build_demo(args.source, args.out, images=False if args.no_images else None)
    return 0


def _cmd_serve(args: argparse.Namespace) -> int:
    from affviz.app.server import serve

    return serve(args.path, host=args.host, port=args.port, read_only=args.read_only, models=args.model,
                 token=args.token, allow_add_model=args.allow_add_model or (),
                 allow_model_code=args.allow_model_code, model_options=_model_options(args),
                 write_delay=args.write_delay)


def _cmd_simulate(args: argparse.Namespace) -> int:
    from affviz.articulated.record import check_primitive

    check_primitive(args.primitive)    # before the dataset is opened: a typo reads and writes nothing
    import warnings

    from affviz.articulated.actionability import write_actionability
    from affviz.articulated.dataset import ArticulatedDataset
    from affviz.articulated.record import simulate

    ds = ArticulatedDataset(args.path)
    with warnings.catch_warnings():   # a torn line's warning reads as the CLI's other messages
        warnings.showwarning = lambda message, *_a, **_k: print(f"affviz: warning: {message}", file=sys.stderr)
        rep = simulate(ds, args.primitive, trials=args.trials, workers=args.workers, seed=args.seed,
                       objects=args.object, move_steps=args.move_steps, settle_steps=args.settle_steps)
        print(f"affviz: recorded {rep.recorded} {rep.primitive} trials ({rep.successes} succeeded) in "
              f"{rep.seconds:.1f} s ({rep.trials_per_second:.1f} trials/s, {args.workers} worker(s)); {rep.already} "
              "were recorded before", file=sys.stderr)
        for object_id in args.object or ds.ids:
            if any(r.get("valid") for r in ds.records(object_id, args.primitive)):
                m = write_actionability(ds, object_id, args.primitive)
                print(f"affviz: wrote {m.path} ({m.trials} valid trials)", file=sys.stderr)
    if rep.failed:
        first = rep.failed[0]
        print(f"affviz: error: {len(rep.failed)} trial(s) failed and were not recorded (first: object {first[0]} "
              f"trial {first[1]}: {first[2]}) — run the same command again to retry them", file=sys.stderr)
        return 1
    return 0


FORMAT_HELP = "laso, piad, piadv2, affordancenet or affviz (default: sniffed from the layout)"
MODEL_HELP = ("a registered model (affviz models), NAME=CHECKPOINT, module:factory, or a folder of saved "
              "predictions (repeatable)")


def _add_model_options(p: argparse.ArgumentParser) -> None:
    """``--text-encoder``, ``--clip``, ``--prompts`` (registry.MODEL_OPTIONS): files some models read."""
    from affviz.models.registry import MODEL_OPTIONS

    for option, help_text in MODEL_OPTIONS.items():
        p.add_argument("--" + option.replace("_", "-"), type=Path, default=None,
                       metavar="DIR" if option == "text_encoder" else "PATH", help=help_text)


def _model_options(args: argparse.Namespace) -> dict[str, Path]:
    """The model options given on the command line, by factory keyword."""
    from affviz.models.registry import MODEL_OPTIONS

    return {o: getattr(args, o) for o in MODEL_OPTIONS if getattr(args, o, None) is not None}


def _cmd_models(args: argparse.Namespace) -> int:
    from affviz.models.registry import describe_models

    for name, doc in describe_models():
        print(f"{name:<16} {doc}")
    return 0


def _check_ray_options(args: argparse.Namespace) -> None:
    if args.workers is not None and args.ray is None:
        raise AffvizError("--workers is the number of Ray workers: it goes with --ray",
                          fix="add --ray (a cluster on this machine) or --ray ADDRESS, or drop --workers")
    if args.workers is not None and args.workers < 1:
        raise AffvizError(f"--workers must be at least 1, got {args.workers}")
    if args.ray is not None:    # before the models load: a wrong address is said at once
        from affviz.cluster import check_reachable

        check_reachable(args.ray)


def _add_ray_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="run the tasks on a Ray cluster (pip install 'affviz[cluster]'): alone, one started on this "
                        "machine; auto, HOST:6379 or ray://HOST:10001 (pip install 'ray[client]') joins a running "
                        "one (the dataset and checkpoints must be at the same path on every machine); same outputs "
                        "as without it")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="with --ray: worker processes, each with its own copy of the model (default: every CPU)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="affviz", description="See, compare and correct 3D affordance datasets.")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("serve", help="open a dataset in the browser (no PATH: the bundled demo)")
    s.add_argument("path", nargs="?", type=Path, default=None)
    s.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    s.add_argument("--port", type=int, default=8080)
    s.add_argument("--model", action="append", default=None, metavar="MODEL",
                   help=MODEL_HELP + "; default: default-text and default-image, except on articulated "
                                     "(partnet) data: no grounding model, the MAAL actionability pane beside the GT")
    s.add_argument("--read-only", action="store_true", help="refuse every edit")
    s.add_argument("--write-delay", type=float, default=None, metavar="S",
                   help="seconds a save's file rewrite may wait, to be coalesced with the next saves (default 2; "
                        "0: at once in the background); every save is in the journal when acknowledged")
    s.add_argument("--token", default=None,
                   help="the secret the page's address must carry (?token=...); default $AFFVIZ_TOKEN, else a "
                        "random one when --host is not loopback, none on loopback")
    s.add_argument("--allow-add-model", nargs="+", action="extend", type=Path, default=None, metavar="DIR",
                   help="let visitors add checkpoints and prediction folders from these folders (Ask > Add a "
                        "model; give PATH before this option); default: registered models only")
    s.add_argument("--allow-model-code", action="store_true",
                   help="let visitors add module:factory models (runs any importable code: trusted visitors only)")
    _add_model_options(s)
    s.set_defaults(func=_cmd_serve)

    i = sub.add_parser("info", help="what a dataset holds, and every problem found in it")
    i.add_argument("path", type=Path)
    i.add_argument("--format", default=None, help=FORMAT_HELP)
    i.add_argument("--json", action="store_true", help="machine-readable output")
    i.add_argument("--tasks", action="store_true",
                   help="list every task (id, split, sample, affordance, query) as tab-separated lines: the ids a "
                        "prediction folder uses")
    i.set_defaults(func=_cmd_info)

    e = sub.add_parser("eval", help="run models over a dataset's tasks and print the field's metric tables",
                       description="The official protocols: LASO averages 3 passes seeded 0, 1, 2; PIAD and "
                                   "PIADv2 make one pass seeded 42; other datasets one pass seeded 0.")
    e.add_argument("path", type=Path)
    e.add_argument("--model", action="append", required=True, metavar="MODEL",
                   help=MODEL_HELP + "; NAME[key=value,...] gives the factory keywords (an ablation: "
                                     "queryme[use_hoi=false]=ckpt.pt); with --settings, {setting} in it is each "
                                     "setting in lower case (best_{setting}.pt -> best_unseen_obj.pt), {Setting} as "
                                     "the folder spells it (IAG_{Setting}.pt -> IAG_Unseen.pt)")
    e.add_argument("--settings", nargs="?", const="", default=None, metavar="SETTINGS",
                   help="QueryMe's Table 1: every model on each setting of a PIAD / PIADv2 folder (Data/<setting>/), "
                        "one table, a column group per setting (default: all it has — PIADv2 Seen,Unseen_obj,"
                        "Unseen_aff, PIAD Seen,Unseen; or a comma list); --split defaults to test")
    e.add_argument("--markdown", action="store_true",
                   help="with --settings: print the table as Markdown, the best of each column in bold")
    e.add_argument("--split", default=None, help="evaluate one split (default: all tasks; test with --settings)")
    e.add_argument("--by", default="", help="extra tables: class, affordance or class,affordance")
    e.add_argument("--votes", type=int, default=None, metavar="N",
                   help="average N passes seeded 0 … N-1 instead of the dataset's protocol")
    e.add_argument("--batch-size", type=int, default=None, metavar="N",
                   help="(task, seed) passes per forward of the model (default 8; the same numbers as 1)")
    e.add_argument("--json", nargs="?", const="-", default=None, metavar="FILE",
                   help="per-task rows and tables as JSON (raw fractions), to FILE or stdout")
    e.add_argument("--csv", type=Path, default=None, metavar="FILE",
                   help="the printed tables as CSV (AUC, aIoU x 100); with --by none, per class and affordance too")
    e.add_argument("--noise-sweep", nargs="?", const="", default=None, metavar="RHOS",
                   help="QueryMe's robustness protocol: AUC as a fraction rho of the points is moved "
                        "(default rho 0,0.15,…,0.85; or give a comma list)")
    e.add_argument("--noise-offset", type=float, default=0.1, metavar="DELTA",
                   help="how far each perturbed point moves, as a fraction of the object's radius (default 0.1)")
    e.add_argument("--plot", type=Path, default=Path("noise_sweep.png"),
                   help="PNG of the noise sweep (default: noise_sweep.png)")
    e.add_argument("--format", default=None, help=FORMAT_HELP)
    e.add_argument("--task", choices=("grounding", "actionability", "2d"), default="grounding",
                   help="2d: IAG-Net 2D's mIoU and F^w_beta per affordance and object on images (PATH, or its 2d/ "
                        "set); actionability: MAAL's F-score and sample-success on an articulated dataset (its own "
                        "options: `affviz eval --task actionability --help`)")
    _add_ray_options(e)
    _add_model_options(e)
    e.set_defaults(func=_cmd_eval)

    r = sub.add_parser("predict", help="save a model's predictions of every task as a folder that eval and serve "
                                       "read back as a model")
    r.add_argument("path", type=Path)
    r.add_argument("--model", required=True, metavar="MODEL", help=MODEL_HELP)
    r.add_argument("--out", type=Path, required=True, help="the prediction folder (one .npy per task id)")
    r.add_argument("--split", default=None, help="one split (default: all tasks)")
    r.add_argument("--votes", type=int, default=None, metavar="N", help="as for eval")
    r.add_argument("--batch-size", type=int, default=None, metavar="N", help="as for eval (default 8)")
    r.add_argument("--overwrite", action="store_true", help="replace the predictions already in --out")
    r.add_argument("--format", default=None, help=FORMAT_HELP)
    _add_ray_options(r)
    _add_model_options(r)
    r.set_defaults(func=_cmd_predict)

    from affviz.highlight_search import PAPER_GRID, grid_size

    def grid_default(key: str) -> str:
        return ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in PAPER_GRID[key])

    hs = sub.add_parser("highlight-search", help="the highlighter paper's grid search on a validation split: IoU at "
                                                 "each configuration's best threshold and aIoU, resumable",
                        description=f"Runs the Point Cloud Affordance Highlighter with every configuration of the "
                                    f"grid (learning rate x depth x augmentations x views x prompt strategy) on every "
                                    f"task of --split and prints the paper's tables (Tables 2-5): per configuration "
                                    f"the best threshold, the IoU there and the aIoU over thresholds 0 ... 0.99 "
                                    f"(step 0.01), then the best configuration per object. The default grid is the "
                                    f"paper's: {grid_size()} configurations per task, each a 500-step optimisation, "
                                    f"so {grid_size() * 500:,} steps per task: hours to days for a split on a CPU "
                                    f"(`affviz bench highlighter` gives the time per step); narrow it with the "
                                    f"options below. Each run is saved in --out as it ends: run the same command "
                                    f"again to go on after a stop.")
    hs.add_argument("path", type=Path)
    hs.add_argument("--split", default="val", help="the validation split (default val)")
    hs.add_argument("--model", default="highlighter", metavar="MODEL",
                    help="the highlighter or a factory of it (module:factory); default highlighter")
    hs.add_argument("--lr", default=grid_default("lr"), help="learning rates (default %(default)s)")
    hs.add_argument("--depth", default=grid_default("depth"), help="network depths (default %(default)s)")
    hs.add_argument("--augs", default=grid_default("augs"), help="augmentations per view (default %(default)s)")
    hs.add_argument("--views", default=grid_default("views"), help="views (default %(default)s)")
    hs.add_argument("--strategy", default=grid_default("strategy"),
                    help="prompt strategies (default %(default)s)")
    hs.add_argument("--affordance", default=None, help="only the tasks of this affordance")
    hs.add_argument("--class", dest="object_class", default=None, metavar="CLASS",
                    help="only the tasks of this object class")
    hs.add_argument("--steps", type=int, default=None, metavar="N",
                    help="steps per run (default: the model's, 500 for highlighter as the paper)")
    hs.add_argument("--seeds", default="0", help="seeds; a run's probabilities are their mean (default 0)")
    hs.add_argument("--out", type=Path, default=Path("highlight-search"),
                    help="where the runs are kept, one file each (default ./highlight-search); the same --out "
                         "resumes")
    hs.add_argument("--json", action="store_true", help="print the tables' figures as JSON instead")
    hs.add_argument("--format", default=None, help=FORMAT_HELP)
    _add_model_options(hs)
    hs.set_defaults(func=_cmd_highlight_search)

    t = sub.add_parser("train", add_help=False, help="train a default model (default-text, default-image, "
                                                     "default-2d), QueryMe (queryme), IAG-Net 2D (iagnet-2d) or an "
                                                     "actionability model "
                                                     "(maal, where2act-critic); `affviz train NAME --help` lists its "
                                                     "options")
    t.add_argument("args", nargs=argparse.REMAINDER)
    t.set_defaults(func=_cmd_train)

    m = sub.add_parser("models", help="list the registered models")
    m.set_defaults(func=_cmd_models)

    d = sub.add_parser("build-demo", help="rebuild the bundled demo dataset from the extracted asset package")
    d.add_argument("--source", type=Path, help="where sweethome3d-furniture was extracted")
    d.add_argument("--out", type=Path)
    d.add_argument("--no-images", action="store_true", help="skip rendering the interaction images (fast)")
    d.add_argument("--add-depth", type=Path, metavar="DEMO_FOLDER",
                   help="only write <image>.depth.npz (depth + camera) beside every image of this built demo")
    d.set_defaults(func=_cmd_build_demo)

    j = sub.add_parser("journal", help="a dataset's edit journal: every edit, with its status; set pending edits "
                                       "aside or move a damaged journal aside")
    j.add_argument("path", type=Path)
    j.add_argument("--sample", default=None, help="only this sample's edits")
    j.add_argument("--drop-pending", nargs="*", type=int, default=None, metavar="ID",
                   help="set pending edits (all, or these ids) aside: never written, kept in the journal")
    j.add_argument("--flush", action="store_true",
                   help="write every pending edit (journaled, not yet in the files) into the dataset files now")
    j.add_argument("--move-aside", action="store_true",
                   help="rename a damaged journal.sqlite to journal.damaged-<time>.sqlite; saves start a new one")
    j.add_argument("--format", default=None, help=FORMAT_HELP)
    j.set_defaults(func=_cmd_journal)

    b = sub.add_parser("bench", help="run benchmarks (by hand; they never fail)")
    b.add_argument("names", nargs="*", help="benchmarks to run (default: all but scale, which writes ~4 GB)")
    b.add_argument("--list", action="store_true", help="list the benchmarks")
    b.add_argument("--json", action="store_true")
    b.add_argument("--quick", action="store_true", help="fewer repeats and smaller fixtures")
    b.set_defaults(func=_cmd_bench)

    sm = sub.add_parser("simulate", help="record Where2Act trials of one primitive on an articulated dataset in "
                                         "SAPIEN, and the actionability label they give; a stopped run resumes")
    sm.add_argument("path", type=Path, help="a folder of PartNet-Mobility object folders")
    sm.add_argument("--primitive", required=True,
                    help="pushing, pushing-up, pushing-left, pulling, pulling-up or pulling-left")
    sm.add_argument("--trials", type=int, default=100, help="trials per object, recorded ones included (default 100)")
    sm.add_argument("--workers", type=int, default=1, help="processes that simulate (default 1)")
    sm.add_argument("--seed", type=int, default=0, help="the run's seed; trial k of an object is drawn from it")
    sm.add_argument("--object", action="append", default=None, metavar="ID", help="only this object (repeatable)")
    sm.add_argument("--move-steps", type=int, default=300, help="physics steps per gripper move (fewer: faster)")
    sm.add_argument("--settle-steps", type=int, default=100, help="physics steps to settle after a move")
    sm.set_defaults(func=_cmd_simulate)
    return p


def _actionability_task(rest: list[str]) -> bool:
    return "--task=actionability" in rest or any(a == "--task" and b == "actionability"
                                                  for a, b in zip(rest, rest[1:]))


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["train"]:  # its options live with the training code
        argv = ["train", "--", *argv[1:]]
    if argv[:1] == ["eval"] and _actionability_task(argv[1:]):   # its own options (no PATH, --dataset)
        from affviz.articulated.evaluation import build_eval_parser

        args = build_eval_parser().parse_args(argv[1:])
    else:
        args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except AffvizError as exc:
        print(f"affviz: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
