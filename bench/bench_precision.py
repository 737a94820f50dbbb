"""How far bfloat16 lands from float32 on a trained agent: the Q-variance scores and the
gradients of one update, on the same data.

Run by hand:  python bench/bench_precision.py RUN_DIR/checkpoint.pt [--rounds 6]
                                              [--transitions 20000] [--batches 5]

It loads a `bher train` checkpoint, plays `--rounds` rounds of exploring episodes with its
policy (one episode per head a round) into a fresh replay, and fills B_h as Algorithm 1
does, scored in float32. Then, with the networks fixed:
- scores: Q variance across the heads of `--transitions` relabeled transitions in bfloat16
  against float32: the median relative difference, the rank correlation, and how much of
  float32's lowest-variance quarter (what the priority draws first) bfloat16's keeps;
- gradients: per head, the cosine between bfloat16's and float32's gradient of the critic's
  loss and of the actor's loss (the update's batched form, over the trunk and the head), on
  `--batches` minibatches of the preset's size. Mixed rows run the actor's forward and
  backward in one precision and the critic's in the other. For scale, the cosine between
  float32's gradients on two different minibatches (the noise of sampling alone).
"""

from __future__ import annotations

import argparse
import tempfile

import numpy as np
import torch

from bher.app.trainer import SyncTrainer
from bher.common.config.settings import from_dict, to_dict
from bher.common.nets.device import precision_context
from bher.common.types import Batch
from bher.learner.checkpoint import load_checkpoint_file
from bher.learner.ddpg import MultiHeadDDPG, _grads
from bher.replay.scorer import score

CPU = torch.device("cpu")


def _flat(grads: list[torch.Tensor]) -> torch.Tensor:
    """[K, n]: every gradient's per-head slice, side by side."""
    return torch.cat([g.float().reshape(g.shape[0], -1) for g in grads], dim=1)


def critic_grad(agent: MultiHeadDDPG, batch: Batch, precision: str) -> torch.Tensor:
    """The batched update's per-head critic gradients (trunk and head) under `precision`."""
    t = batch.transitions
    o, g, u, r, o2 = (torch.as_tensor(a) for a in (t.o, t.g, t.u, t.r, t.o2))
    w = torch.as_tensor(batch.weights)
    x, x2 = agent.norm(o, g), agent.norm(o2, g)
    with precision_context(CPU, precision):
        y = agent.td_target(x2, r)
        probes = agent.critic.net.trunk_probes()
        q = agent.critic(x, u, probes)
        loss = (w * (q - y).pow(2)).mean(dim=1)
        trunk, heads = _grads(loss.sum(), probes, agent.critic.net.head_parameters())
    return _flat(trunk + heads)


def actor_grad(agent: MultiHeadDDPG, batch: Batch, actor: str, critic: str) -> torch.Tensor:
    """The per-head actor gradients, the actor's passes in `actor`, the critic's in `critic`."""
    t = batch.transitions
    x = agent.norm(torch.as_tensor(t.o), torch.as_tensor(t.g))
    w = torch.as_tensor(batch.weights)
    probes = agent.actor.net.trunk_probes()
    with precision_context(CPU, actor):
        pi = agent.actor(x, probes)
    with precision_context(CPU, critic):
        q_pi = agent.critic(x, pi.float())
    loss = agent._actor_loss(pi, q_pi, w)
    trunk, heads = _grads(loss.sum(), probes, agent.actor.net.head_parameters())
    return _flat(trunk + heads)


def _ranks(a: np.ndarray) -> np.ndarray:
    return np.argsort(np.argsort(a)).astype(np.float64)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("checkpoint", help="a bher train checkpoint.pt")
    p.add_argument("--rounds", type=int, default=6, help="rounds of exploring episodes")
    p.add_argument("--transitions", type=int, default=20000, help="transitions scored")
    p.add_argument("--batches", type=int, default=5, help="minibatches per gradient row")
    args = p.parse_args()
    torch.set_num_threads(1)
    state = load_checkpoint_file(args.checkpoint)
    with tempfile.TemporaryDirectory(prefix="bench_precision-") as tmp:
        values = to_dict(from_dict(state["config"]))
        values |= {"out": tmp, "env_workers": 1, "torch_threads": 1}
        values["agent"] = {**values["agent"], "precision": "float32"}
        trainer = SyncTrainer(from_dict(values), progress=False, verbose=False,
                              tensorboard=False)
        try:
            run(trainer, state, args)
        finally:
            trainer.close()


def run(trainer: SyncTrainer, state: dict, args: argparse.Namespace) -> None:
    agent, replay, cfg = trainer.agent, trainer.replay.core, trainer.cfg
    agent.load_state_dict(state["agent"])
    trainer.explorer.policy.load_weights(agent.actor_state(), agent.norm_state(), 0)
    for _ in range(args.rounds):
        replay.insert(trainer.explorer.generate(explore=True))
    agent.set_normalizer(replay.o_stats.state_dict(), replay.g_stats.state_dict())
    replay.refill(lambda t: score(agent.critic, agent.norm, t, CPU, "float32"))
    print(f"{cfg.env}, epoch {state.get('epoch')}, {replay.inserted} episodes of its policy; "
          f"minibatches of {cfg.agent.heads} x {cfg.batch_size}\n")

    tr = replay.draw(args.transitions)
    v32 = score(agent.critic, agent.norm, tr, CPU, "float32")
    v16 = score(agent.critic, agent.norm, tr, CPU, "bfloat16")
    rel = np.abs(v16 - v32) / np.maximum(v32, 1e-12)
    rank_corr = float(np.corrcoef(_ranks(v32), _ranks(v16))[0, 1])
    quarter = len(v32) // 4
    kept = len(set(np.argsort(v32)[:quarter]) & set(np.argsort(v16)[:quarter])) / quarter
    print("| Q variance, bfloat16 against float32 | value |\n|---|---|")
    print(f"| float32 median variance | {np.median(v32):.3g} |")
    print(f"| median relative difference | {np.median(rel):.3f} |")
    print(f"| 90th percentile relative difference | {np.quantile(rel, 0.9):.3f} |")
    print(f"| rank correlation | {rank_corr:.4f} |")
    print(f"| float32's lowest-variance quarter kept | {kept:.3f} |\n")

    def cos(a: torch.Tensor, b: torch.Tensor) -> list[float]:
        return torch.nn.functional.cosine_similarity(a, b, dim=1).tolist()

    rows: dict[str, list[float]] = {
        "critic, float32 on another minibatch": [], "critic, bfloat16": [],
        "actor, float32 on another minibatch": [], "actor, bfloat16": [],
        "actor, its passes float32, the critic's bfloat16": [],
        "actor, its passes bfloat16, the critic's float32": []}
    for _ in range(args.batches):
        batch, other = (replay.sample(cfg.agent.heads, cfg.batch_size) for _ in range(2))
        c32 = critic_grad(agent, batch, "float32")
        rows["critic, float32 on another minibatch"] += cos(c32, critic_grad(agent, other,
                                                                              "float32"))
        rows["critic, bfloat16"] += cos(c32, critic_grad(agent, batch, "bfloat16"))
        a32 = actor_grad(agent, batch, "float32", "float32")
        rows["actor, float32 on another minibatch"] += cos(a32, actor_grad(agent, other,
                                                                            "float32", "float32"))
        for name, actor, critic in (("actor, bfloat16", "bfloat16", "bfloat16"),
                                    ("actor, its passes float32, the critic's bfloat16",
                                     "float32", "bfloat16"),
                                    ("actor, its passes bfloat16, the critic's float32",
                                     "bfloat16", "float32")):
            rows[name] += cos(a32, actor_grad(agent, batch, actor, critic))
    print(f"| gradient cosine against float32 ({args.batches} minibatches x "
          f"{cfg.agent.heads} heads) | min | 10th percentile | median |\n|---|---|---|---|")
    for name, values in rows.items():
        v = np.asarray(values)
        print(f"| {name} | {v.min():.3f} | {np.quantile(v, 0.1):.3f} | {np.median(v):.4f} |")


if __name__ == "__main__":
    main()
