"""`asvnav vessel`: run one vessel's decision runtime over Zenoh.

Argparse-level imports only: zenoh, onnxruntime and the policies load when the command runs.
"""

from __future__ import annotations

import argparse

from asvnav.argtypes import interval_seconds
from asvnav.policies.base import VESSEL_POLICIES
from asvnav.zenoh_session import add_zenoh_args, config_from_args

#: Each base policy, also behind the safety layer ("+shield", see docs/safety.md).
POLICIES = VESSEL_POLICIES

_DESCRIPTION = """\
Run the decision loop of one vessel. The vessel subscribes to its observations on
asvnav/<RUN>/vessel/<ID>/obs, answers each with an action on .../action (same episode and
step), serves its status on .../status (JSON) and holds the liveliness token .../alive
while it runs. SIGINT or SIGTERM stop it cleanly.

Learned policies (iqn, adaptive-iqn, dqn) run an asvnav ONNX model (--model, default the
shipped <algo>.onnx: see `asvnav model list`). The model file is watched: replace it
atomically (write a temporary file next to it, then rename it over the old one) and the
vessel validates the new model and swaps it in between two decisions; a bad file keeps the
old model and shows up in the status. A query on .../control/reload with {"path": NEW}
switches to another file under --models-dir.
"""

_EPILOG = """\
examples:
  asvnav vessel --id 0 --run trial1 --policy adaptive-iqn
  asvnav vessel --id 3 --run trial1 --policy apf --zenoh-mode client --connect tcp/10.0.0.1:7447
  asvnav vessel --id 1 --run lab --policy iqn --risk 0.25 \\
      --no-multicast-scouting --connect tcp/127.0.0.1:7447

See docs/protocol.md (wire format) and docs/runtime.md (operation, deployment).
"""


def register(sub: argparse._SubParsersAction) -> None:
    """Add the `vessel` subcommand."""
    p = sub.add_parser(
        "vessel",
        help="run one vessel's decision runtime (obs in, actions out over Zenoh)",
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--id", required=True, metavar="ID", help="vessel id (integer, e.g. 0)")
    p.add_argument(
        "--run", required=True, metavar="RUN", help="run id ([A-Za-z0-9_.-], up to 32 chars)"
    )
    p.add_argument("--policy", default="adaptive-iqn+shield", choices=POLICIES,
                   metavar="POLICY",
                   help="decision policy: adaptive-iqn, iqn, dqn, apf or rvo; with "
                   "'+shield' behind the safety layer (default adaptive-iqn+shield, the "
                   "safe policy of docs/safety.md)")
    p.add_argument(
        "--model",
        metavar="PATH",
        help="ONNX model for iqn/adaptive-iqn/dqn (default the shipped iqn.onnx or dqn.onnx, "
        "see `asvnav model list`); watched for changes",
    )
    p.add_argument(
        "--risk",
        metavar="greedy|adaptive|PHI",
        help="IQN risk: greedy (phi=1, the iqn default), adaptive (CVaR from the nearest "
        "obstacle), or a fixed CVaR threshold PHI in (0, 1]",
    )
    p.add_argument(
        "--taus",
        choices=("random", "grid"),
        help="IQN quantile fractions: random per decision (default) or a fixed grid",
    )
    p.add_argument("--k", type=int, metavar="K", help="IQN quantile samples per decision")
    p.add_argument("--seed", type=int, metavar="N", help="IQN random seed (default 0)")
    p.add_argument(
        "--models-dir",
        metavar="DIR",
        help="the only directory control/reload may load models from (default: the "
        "directory of --model); regular files up to 64 MiB",
    )
    p.add_argument(
        "--watch-interval",
        type=interval_seconds,
        default=0.5,
        metavar="SEC",
        help="how often the model file is checked for a new version (default 0.5)",
    )
    p.add_argument(
        "--profile-stages",
        action="store_true",
        help="time each stage of every decision and report the figures in the status "
        "reply (stage_us; see docs/runtime.md); costs about 1 us per decision",
    )
    p.add_argument(
        "--generic-path",
        action="store_true",
        help="decide every observation on the generic (batched) path instead of the fast "
        "single-decision one; same actions, slower (for comparisons)",
    )
    from asvnav.policies.commands import add_shield_args

    add_shield_args(p)
    add_zenoh_args(p, modes=("peer", "client"), legacy_mode=True)
    p.set_defaults(func=_run_vessel)


def _run_vessel(args: argparse.Namespace) -> int:
    import logging

    from asvnav.errors import UserError
    from asvnav.policies.commands import shielded_policy
    from asvnav.runtime import vessel

    # the vessel's life events (up, model swaps, down) show at the default log level
    runtime_log = logging.getLogger("asvnav.runtime")
    if runtime_log.getEffectiveLevel() > logging.INFO:
        runtime_log.setLevel(logging.INFO)

    extra: dict[str, object] = {}
    for name, key in (("taus", "taus"), ("k", "K"), ("seed", "seed")):
        value = getattr(args, name)
        if value is not None:
            if args.policy.removesuffix("+shield") not in ("iqn", "adaptive-iqn"):
                raise UserError(f"--{name} applies to iqn policies, not to --policy {args.policy}")
            extra[key] = value
    policy, extra = shielded_policy(args, args.policy, extra)
    try:
        vessel_id = int(args.id)
    except ValueError:
        raise UserError(f"--id must be an integer, got {args.id!r}") from None
    return vessel.main(
        config_from_args(args),
        vessel_id,
        args.run,
        policy,
        model=args.model,
        risk=args.risk,
        extra_params=extra,
        watch_interval=args.watch_interval,
        connect_timeout=args.connect_timeout,
        models_dir=args.models_dir,
        fast_path=not args.generic_path,
        profile_stages=args.profile_stages,
    )
