"""How far the safety layer is from its bound: the layer with the TRUE current field.

A diagnostic, not a policy: no vessel knows the field. Each decision of the shielded
adaptive IQN gets the simulator's own Rankine vortices in the vessel's ego frame
(`ShieldedPolicy.oracle_field`), so that its predictions have no current error left. The
difference to the same layer with its own current model is what a perfect current
estimate would be worth (docs/safety.md, "What limits it").

    python tools/shield_oracle.py out/val/obst_l4.json --seeds 0 1 2 --horizon 3 4
    python tools/shield_oracle.py out/val/obst_l4.json --no-oracle   # the plain layer
"""

from __future__ import annotations

import argparse
import math
import statistics
from typing import Any

import numpy as np

from asvnav.policies.base import make_policy
from asvnav.policies.evaluate import rollout, summarize
from asvnav.sim.batch import BatchSim
from asvnav.sim.files import load_scenarios


class OracleCurrents:
    """A shielded policy fed the true field of the simulation it decides in."""

    def __init__(self, shielded: Any, use: bool = True) -> None:
        self.pol = shielded
        self.use = use
        self.name = shielded.name + ("+oracle" if use else "")
        self.sim: BatchSim | None = None
        self.last_changed = np.zeros(0, dtype=bool)

    def reset(self) -> None:
        self.pol.reset()

    def field(self, n_rows: int) -> tuple[np.ndarray, np.ndarray]:
        """(vortex rows [B, V, 4] in each live vessel's ego frame, count [B])."""
        sim = self.sim
        assert sim is not None
        idx = np.argwhere(sim.active & sim.running[:, None])  # rollout's row order
        assert len(idx) == n_rows
        fld = np.zeros((n_rows, sim.V, 4))
        nf = np.zeros(n_rows, dtype=np.int64)
        for i, (e, r) in enumerate(idx):
            n = int(sim.n_cores[e])
            c, s = math.cos(sim.theta[e, r]), math.sin(sim.theta[e, r])
            d = sim.core_pos[e, :n] - sim.pos[e, r]
            fld[i, :n, 0] = c * d[:, 0] + s * d[:, 1]
            fld[i, :n, 1] = -s * d[:, 0] + c * d[:, 1]
            sign = np.where(sim.core_cw[e, :n] != 0, 1.0, -1.0)
            fld[i, :n, 2] = sim.core_gamma[e, :n] / (2 * math.pi) * sign
            fld[i, :n, 3] = sim.env_params[e, 0]
            nf[i] = n
        return fld, nf

    def act_keyed(self, obs: np.ndarray, keys: np.ndarray) -> np.ndarray:
        if self.use:
            self.pol.oracle_field = self.field(len(obs))
        acts = self.pol.act_keyed(obs, keys)
        self.last_changed = self.pol.last_changed
        return acts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("scenarios", help="scenario file (e.g. one of `asvnav sim generate`)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--horizon", type=float, nargs="+", default=[4.0])
    ap.add_argument("--current", default="linear+learned",
                    help="the layer's own model (used where no oracle is given)")
    ap.add_argument("--no-oracle", action="store_true", help="the plain layer, for reference")
    args = ap.parse_args()
    scs = load_scenarios(args.scenarios)
    for h in args.horizon:
        rates = []
        for seed in args.seeds:
            wrapped = OracleCurrents(make_policy("adaptive-iqn+shield", seed=seed,
                                                 shield_horizon=h,
                                                 shield_current=args.current),
                                     use=not args.no_oracle)

            def attach(sim: BatchSim, w: OracleCurrents = wrapped) -> None:
                w.sim = sim

            recs = rollout(scs, wrapped, keep_trajectories=False, on_sim=attach)
            s = summarize(recs)["all"]
            rates.append(100 * s["success_rate"])
            print(f"{wrapped.name} horizon {h:g} s seed {seed}: success {rates[-1]:.1f}% "
                  f"(obstacle {s['collisions_obstacle']}, vessel {s['collisions_vessel']}, "
                  f"timeouts {s['timeouts']})", flush=True)
        sd = statistics.stdev(rates) if len(rates) > 1 else 0.0
        print(f"horizon {h:g} s: {statistics.mean(rates):.1f} +- {sd:.1f}% over seeds "
              f"{' '.join(map(str, args.seeds))}")


if __name__ == "__main__":
    main()
