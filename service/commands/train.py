"""`edgeroute train generic|preference`: DQN training in SUMO (simulator_bridge.training)."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from models.bundle import load_bundle
from models.dqn import DQNConfig
from models.errors import EdgerouteError
from models.features import feature_spec
from models.preferences import PreferenceVector
from models.rewards import RewardWeights


def register(sub: argparse._SubParsersAction) -> None:
    train = sub.add_parser("train", help="train the generic model or a preference model in SUMO")
    kinds = train.add_subparsers(dest="kind", required=True, metavar="KIND")
    for kind in ("generic", "preference"):
        p = kinds.add_parser(kind, help=f"train a {kind} model")
        p.add_argument("--scenario", required=True, type=Path, help="scenario folder (edgeroute scenario build)")
        p.add_argument("--out", type=Path, default=Path("runs"), help="folder for the bundle and curves")
        p.add_argument("--episodes", type=int, default=300)
        p.add_argument("--time-budget-min", type=float, default=None, help="stop at the first evaluation after this many minutes")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--period", default="morning")
        p.add_argument("--eval-every", type=int, default=30)
        p.add_argument("--gamma", type=float, default=DQNConfig.gamma, help="discount of the TD target, in [0, 1); 0 learns the one-step reward")
        p.add_argument(
            "--learning-rate-end", type=float, default=None,
            help="anneal Adam's step size linearly to this over the run's gradient steps (default: constant)",
        )  # fmt: skip
        p.add_argument("--id", dest="bundle_id", default=None, help="bundle id (default: generic / the model name)")
        p.add_argument("--no-progress", action="store_true")
        if kind == "preference":
            p.add_argument("--from", dest="init", required=True, type=Path, help="the generic bundle to fine-tune")
            p.add_argument("--model", choices=["dpm-v1", "dpm-v2"], help="one of the paper's two preference vectors")
            p.add_argument("--vector", help="road_type,lanes,complexity,traffic, e.g. straight,two,simple,low")
            p.add_argument("--priorities", default="road_type,lanes")
            p.add_argument("--epsilon-start", type=float, default=0.3, help="exploration when fine-tuning starts")
        p.set_defaults(handler=_run)


def _preference(args: argparse.Namespace) -> tuple[str, PreferenceVector]:
    from simulator_bridge.training import PREFERENCE_MODELS

    if args.model and args.vector:
        raise EdgerouteError("give either --model or --vector, not both")
    if args.model:
        return args.model, PREFERENCE_MODELS[args.model]
    if not args.vector:
        raise EdgerouteError("a preference model needs --model dpm-v1|dpm-v2 or --vector road_type,lanes,complexity,traffic")
    values = [v.strip() for v in args.vector.split(",")]
    if len(values) != 4:
        raise EdgerouteError(f"--vector needs 4 comma-separated values (road_type,lanes,complexity,traffic), got {len(values)}")
    priorities = tuple(p for p in args.priorities.split(",") if p)
    pref = PreferenceVector(*values, priorities=priorities)
    return "pref-" + "-".join(values), pref


def _run(args: argparse.Namespace) -> int:
    from simulator_bridge.route_env import EnvConfig
    from simulator_bridge.scenario import Scenario
    from simulator_bridge.training import TrainConfig, train

    scenario = Scenario.load(args.scenario)
    if args.episodes < 1:
        raise EdgerouteError("--episodes must be at least 1")
    if not 0 <= args.gamma < 1:
        raise EdgerouteError(f"--gamma must be in [0, 1) (0 learns the one-step reward), got {args.gamma}")
    init = None
    # Half as many gradient steps as requests, on batches of 16: SUMO and the updates share 2 cores.
    dqn = DQNConfig(seed=args.seed, batch_size=16, train_frequency=2, gamma=args.gamma)
    if args.kind == "generic":
        bundle_id, pref, weights = args.bundle_id or "generic", None, RewardWeights.GENERIC
    else:
        name, pref = _preference(args)
        bundle_id, weights = args.bundle_id or name, RewardWeights.PREFERENCE
        init = load_bundle(args.init, expected_fingerprint=scenario.network.fingerprint, expected_feature_spec=feature_spec())
        # Fine-tuning starts from a policy that already routes well: explore less, and sooner.
        dqn = DQNConfig(
            seed=args.seed, batch_size=16, train_frequency=2, gamma=args.gamma,
            epsilon_start=args.epsilon_start, exploration_steps=3_000, learning_starts=300,
        )
    env = EnvConfig()
    if args.learning_rate_end is not None:
        # Over the gradient steps that --episodes allows, so the schedule is a function of the arguments.
        steps = args.episodes * env.requests_per_episode
        updates = max(0, steps - dqn.learning_starts) // dqn.train_frequency
        try:
            # Built even when the run is too short for any gradient step, so a bad value is refused
            # whatever --episodes says; such a run has no step size to anneal and keeps ``dqn``.
            annealed = replace(dqn, learning_rate_end=args.learning_rate_end, learning_rate_decay_updates=max(updates, 1))
        except ValueError as exc:
            raise EdgerouteError(f"--learning-rate-end: {exc}") from None
        dqn = annealed if updates > 0 else dqn
    config = TrainConfig(
        bundle_id=bundle_id,
        weights=weights,
        preference=pref,
        episodes=args.episodes,
        time_budget_s=None if args.time_budget_min is None else args.time_budget_min * 60.0,
        eval_every=args.eval_every,
        period=args.period,
        seed=args.seed,
        env=env,
    )
    result = train(scenario, config, args.out, dqn=dqn, init_from=init, progress=not args.no_progress)
    print(
        f"{result.bundle_path}: {result.episodes} episodes in {result.wall_s / 60:.1f} min "
        f"({result.episodes_per_minute:.1f}/min), best evaluation reward {result.best_eval_reward:.3f}"
    )
    return 0
