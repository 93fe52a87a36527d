"""Speed figures of chaos_naf (prints numbers; asserts nothing).

    .venv/bin/python benchmarks/bench.py            # paper settings (a few minutes on 2 cores)
    .venv/bin/python benchmarks/bench.py --quick    # a smaller version (well under a minute)
    .venv/bin/python benchmarks/bench.py --json     # also print the figures as one JSON object
    .venv/bin/python benchmarks/bench.py --book-runs   # also time the book's two 100-learner runs (~15 min)

Figures:

1. uncontrolled map updates per second: ``GumowskiMira.iterate_uncontrolled`` on one chunk of
   16384 states, ``GumowskiMira.step`` on the same chunk, and the whole region estimation;
2. region estimation wall time with the paper's settings (goal: <= 2 s);
3. training seconds per episode for E = 1 and E = 100 learners stepped together, with K = 10800
   (goal: ratio <= 5, and 100 learners x 60 episodes extrapolated under 10 minutes). An episode is
   one behaviour of Algorithm 1 plus the greedy evaluation that follows it (``Config.eval_starts``
   starts per learner); both are timed separately by wrapping the trainer's methods;
4. with ``--book-runs``: the wall time of the book's two 100-learner runs end to end, trained
   afresh (never read from the cache): the paper's method with 40 behaviours and ``bias-removal``
   with its restarts, probes, self-checks and retraining.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from contextlib import contextmanager

import numpy as np


def _rate(count: float, seconds: float) -> str:
    return f"{count / seconds / 1e6:8.1f} M updates/s"


def bench_map(chunk: int, steps: int) -> dict:
    from chaos_naf.systems import GumowskiMira

    system = GumowskiMira()
    rng = np.random.default_rng(0)
    x0 = rng.uniform(-3, 3, size=(chunk, 2))
    system.iterate_uncontrolled(x0[:, 0].copy(), x0[:, 1].copy(), 10, lambda *a: None)  # warm up
    started = time.perf_counter()
    system.iterate_uncontrolled(x0[:, 0].copy(), x0[:, 1].copy(), steps, lambda *a: None)
    fast = time.perf_counter() - started
    x = x0.copy()
    started = time.perf_counter()
    for _ in range(steps):
        x = system.step(x)
    plain = time.perf_counter() - started
    return {"chunk": chunk, "steps": steps, "iterate_uncontrolled_updates_per_s": chunk * steps / fast,
            "step_updates_per_s": chunk * steps / plain}


def bench_region(config) -> dict:
    from chaos_naf.region import estimate_fixed_points
    from chaos_naf.systems import GumowskiMira

    started = time.perf_counter()
    estimate = estimate_fixed_points(GumowskiMira(config.b, config.eta), n_initial=config.observe_initial,
                                     n_steps=config.observe_steps, eps=config.eps, p=config.p,
                                     seed=config.region_seed, init_low=config.init_low, init_high=config.init_high)
    wall = time.perf_counter() - started
    return {"observe_initial": config.observe_initial, "observe_steps": config.observe_steps,
            "n_observed": estimate.n_observed, "n_kept": int(len(estimate.samples)),
            "fixed_point": estimate.fixed_point.tolist(), "wall_s": wall,
            "updates_per_s": estimate.n_observed / wall}


@contextmanager
def _timed_trainer(timings: dict):
    """Wrap the trainer's behaviour and greedy evaluation to time them (benchmark only)."""
    from chaos_naf import trainer

    originals = {name: getattr(trainer._Learners, name) for name in ("behaviour", "greedy_metrics")}

    def wrap(name):
        original = originals[name]

        def timed(self, *args, **kwargs):
            started = time.perf_counter()
            try:
                return original(self, *args, **kwargs)
            finally:
                timings.setdefault(name, []).append(time.perf_counter() - started)
        return timed

    for name in originals:
        setattr(trainer._Learners, name, wrap(name))
    try:
        yield
    finally:
        for name, original in originals.items():
            setattr(trainer._Learners, name, original)


def bench_training(config, task, learners: int) -> dict:
    from chaos_naf.trainer import train

    timings: dict = {}
    with _timed_trainer(timings):
        result = train(config, seeds=list(range(learners)), task=task, progress=False)
    behaviours = timings["behaviour"]
    evaluations = timings["greedy_metrics"]
    per_episode_eval = evaluations[:-1]           # the last call is the final evaluation
    episode = [b + e for b, e in zip(behaviours, per_episode_eval)]
    return {"learners": learners, "episodes": config.behaviours, "K": config.steps_per_behaviour,
            "wall_s": result.wall_time_s, "behaviour_s": float(np.mean(behaviours)),
            "episode_eval_s": float(np.mean(per_episode_eval)), "episode_s": float(np.mean(episode)),
            "final_eval_s": evaluations[-1]}


def bench_book_runs() -> dict:
    from chaos_naf.experiments import BOOK_SEEDS, improved_config, paper_config
    from chaos_naf.trainer import train

    figures = {}
    for name, config in (("paper", paper_config()), ("bias-removal", improved_config())):
        started = time.perf_counter()
        result = train(config, BOOK_SEEDS, progress=True)
        figures[name] = {"learners": len(BOOK_SEEDS), "behaviours": config.behaviours,
                         "wall_s": time.perf_counter() - started,
                         "retrained_learners": int((np.asarray(result.attempts) > 1).sum())}
    return figures


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="smaller sizes (for a smoke test)")
    parser.add_argument("--json", action="store_true", help="also print all figures as one JSON object")
    parser.add_argument("--learners", type=int, default=None, help="the large E (default 100, quick: 20)")
    parser.add_argument("--book-runs", action="store_true",
                        help="also time the book's two 100-learner runs end to end (about 15 minutes)")
    args = parser.parse_args(argv)
    if args.learners is not None and args.learners < 2:
        parser.error(f"--learners must be at least 2; got {args.learners}")

    import torch

    from chaos_naf.config import Config
    from chaos_naf.task import make_task

    quick = args.quick
    large = args.learners or (20 if quick else 100)
    print(f"chaos_naf benchmark ({'quick' if quick else 'paper settings'}); python {platform.python_version()}, "
          f"numpy {np.__version__}, torch {torch.__version__} (training on 1 thread), "
          f"{os.cpu_count()} cpu(s), load average {os.getloadavg()[0]:.1f}")
    figures: dict = {"quick": quick}

    figures["map"] = m = bench_map(16384, 200 if quick else 1000)
    print("\n1. uncontrolled Gumowski-Mira map, chunk of 16384 states")
    print(f"   iterate_uncontrolled  {_rate(m['chunk'] * m['steps'], m['chunk'] * m['steps'] / m['iterate_uncontrolled_updates_per_s'])}")
    print(f"   step                  {_rate(m['chunk'] * m['steps'], m['chunk'] * m['steps'] / m['step_updates_per_s'])}")

    region_config = Config(observe_initial=2000) if quick else Config()
    figures["region"] = r = bench_region(region_config)
    print(f"\n2. region estimation ({r['observe_initial']} x {r['observe_steps']} = {r['n_observed']:.2e} updates, "
          f"eps {region_config.eps}, p {region_config.p})")
    print(f"   wall time {r['wall_s']:.2f} s (goal <= 2 s with the paper's settings), "
          f"{r['updates_per_s'] / 1e6:.1f} M updates/s, {r['n_kept']} kept, "
          f"x_hat_f = [{r['fixed_point'][0]:.4f}, {r['fixed_point'][1]:.4f}]")

    K = 2000 if quick else Config.steps_per_behaviour
    train_config = Config(behaviours=2, steps_per_behaviour=K, observe_initial=region_config.observe_initial,
                          final_eval_starts=Config.eval_starts)
    task = make_task(train_config)
    print(f"\n3. training, K = {K}, {train_config.behaviours} episodes, eval_starts = {train_config.eval_starts} "
          f"(region estimated once, outside the timing)")
    runs = []
    for E in (1, large):
        run = bench_training(train_config, task, E)
        runs.append(run)
        print(f"   E = {E:>3}: {run['episode_s']:7.2f} s per episode (behaviour {run['behaviour_s']:.2f} s + greedy "
              f"evaluation {run['episode_eval_s']:.2f} s), {run['episode_s'] / E:.3f} s per learner-episode",
              flush=True)
    one, many = runs
    ratio = many["episode_s"] / one["episode_s"]
    extrapolated = 60 * many["episode_s"] * (Config.steps_per_behaviour / K)
    print(f"   ratio E={large} / E=1: {ratio:.1f} (goal <= 5)")
    print(f"   {large} learners x 60 episodes of K = 10800, extrapolated: {extrapolated / 60:.1f} min "
          f"(goal < 10 min for 100 learners; final evaluation not included)")
    figures["training"] = {"runs": runs, "ratio": ratio, "extrapolated_60_episodes_s": extrapolated}
    if args.book_runs:
        figures["book_runs"] = book = bench_book_runs()
        print("\n4. the book's 100-learner runs, trained afresh")
        for name, run in book.items():
            print(f"   {name:13s} {run['behaviours']} behaviours: {run['wall_s'] / 60:.1f} min"
                  f" ({run['retrained_learners']} learners retrained)")
    if args.json:
        print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
