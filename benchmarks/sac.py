"""One SAC update (TorchRL's ``SACLoss``, two Q-nets, Adam, soft target update) per
variant, side by side in one process: milliseconds per update.

Run by hand: ``python benchmarks/sac.py [--domain quadruped_walk --batch 256
--hidden 256 256]``. Variants: the Q-nets batched under ``vmap`` (TorchRL's default)
and in a Python loop (``deactivate_vmap=True``, what the recipe builds on CPU), at one
and at all torch threads. Rounds alternate which variant goes first; the median of the
rounds is printed with the CPU kind. Also checks that both variants give the same
losses on the same batch and weights.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from torchrl.objectives import SACLoss, SoftUpdate

from torchrl_pref.envs import make_env
from torchrl_pref.modules.precision import cpu_kind, native_bf16


def build(env, hidden, vmap: bool, seed: int = 0):
    from tensordict.nn import TensorDictModule
    from torch import nn
    from torchrl.modules import (
        MLP,
        NormalParamExtractor,
        ProbabilisticActor,
        TanhNormal,
        ValueOperator,
    )

    torch.manual_seed(seed)
    obs = env.observation_spec["observation"].shape[-1]
    act = env.action_spec_unbatched.shape[-1]
    spec = env.action_spec_unbatched
    actor = ProbabilisticActor(
        TensorDictModule(
            nn.Sequential(
                MLP(
                    in_features=obs,
                    out_features=2 * act,
                    num_cells=hidden,
                    activation_class=nn.ReLU,
                ),
                NormalParamExtractor(scale_mapping="biased_softplus_1.0", scale_lb=1e-4),
            ),
            in_keys=["observation"],
            out_keys=["loc", "scale"],
        ),
        in_keys=["loc", "scale"],
        spec=spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
    )
    qvalue = ValueOperator(
        MLP(in_features=obs + act, out_features=1, num_cells=hidden, activation_class=nn.ReLU),
        in_keys=["observation", "action"],
    )
    loss = SACLoss(
        actor_network=actor,
        qvalue_network=qvalue,
        num_qvalue_nets=2,
        loss_function="l2",
        alpha_init=0.1,
        min_alpha=0.01,
        delay_qvalue=True,
        deactivate_vmap=not vmap,
    )
    loss.make_value_estimator(gamma=0.99)
    return loss, SoftUpdate(loss, tau=0.005), torch.optim.Adam(loss.parameters(), lr=3e-4)


def update(loss, target, optimizer, batch) -> None:
    out = loss(batch.clone())
    optimizer.zero_grad()
    (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
    optimizer.step()
    target.step()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--domain", default="quadruped_walk")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    parser.add_argument("--updates", type=int, default=100)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    env = make_env(args.domain, seed=0, pixels=False)
    data = env.rollout(1000, break_when_any_done=False)
    batch = data[torch.randint(0, data.shape[0], (args.batch,))].clone()
    batch["next", "reward"] = torch.randn(args.batch, 1)
    env.close()

    # the same weights and batch: the two variants' losses agree
    vmapped, looped = build(env, args.hidden, True), build(env, args.hidden, False)
    torch.manual_seed(1)
    a = vmapped[0](batch.clone())
    torch.manual_seed(1)
    b = looped[0](batch.clone())
    same = all(
        torch.allclose(a[k], b[k], rtol=1e-5, atol=1e-6) for k in ("loss_qvalue", "loss_actor")
    )

    threads = torch.get_num_threads()
    variants = {
        (name, n): (build(env, args.hidden, vmap), n)
        for name, vmap in (("vmap", True), ("loop", False))
        for n in sorted({1, threads})
    }
    times: dict = {key: [] for key in variants}
    for r in range(args.rounds):
        order = list(variants) if r % 2 == 0 else list(reversed(variants))
        for key in order:
            (loss, target, optimizer), n = variants[key]
            torch.set_num_threads(n)
            for _ in range(5):
                update(loss, target, optimizer, batch)
            start = time.perf_counter()
            for _ in range(args.updates):
                update(loss, target, optimizer, batch)
            times[key].append((time.perf_counter() - start) / args.updates * 1000)
    torch.set_num_threads(threads)
    print(f"{cpu_kind()}, native bf16 {native_bf16('cpu')}, torch {torch.__version__}")
    print(
        f"{args.domain}: batch {args.batch}, hidden {args.hidden}; median of {args.rounds} "
        f"rounds of {args.updates} updates; losses of vmap and loop agree: {same}"
    )
    for (name, n), values in times.items():
        print(f"  Q-nets {name:>4}, {n} thread(s): {statistics.median(values):6.2f} ms/update")


if __name__ == "__main__":
    main()
