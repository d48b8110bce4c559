"""Training the seeds of a generator together (one vmapped ensemble) against one at a time.

    python benchmarks/ensemble.py --cache C [--model traj-cvae] [--seeds 0 1 2] [--epochs 1]

Trains the model once per seed with Lightning's `Trainer.fit` (the baseline, as a training of
one seed alone) and then all seeds as one ensemble (`bivo.models.ensemble.train_ensemble`),
on the same cache, in the same run. Prints each wall time and the ratio of the ensemble to
the seeds trained one after the other.
"""

from __future__ import annotations

import argparse
import time

import lightning as L
import torch

from bivo.data.datamodules import GeneratorDataModule
from bivo.evaluation.elbo import DEFAULT_LR, MODELS
from bivo.models.ensemble import train_ensemble
from bivo.models.generator import TrajectoryGenerator


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", required=True)
    ap.add_argument("--model", default="traj-cvae", choices=list(MODELS))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--epochs", type=int, default=1)
    ap.add_argument("--batch-size", type=int, default=128)
    args = ap.parse_args()
    cond, label = MODELS[args.model]
    alone = []
    for s in args.seeds:
        t = time.perf_counter()
        L.seed_everything(s, workers=True, verbose=False)
        model = TrajectoryGenerator(cond, lr=DEFAULT_LR)
        trainer = L.Trainer(max_epochs=args.epochs, accelerator="cpu", devices=1, logger=False,
                            enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                            deterministic=True, num_sanity_val_steps=0, limit_val_batches=0)
        trainer.fit(model, datamodule=GeneratorDataModule(args.cache, batch_size=args.batch_size, conditioning=cond,
                                                          seed=s))
        alone.append(time.perf_counter() - t)
    t = time.perf_counter()
    _, rec = train_ensemble(args.seeds, args.cache, cond, args.epochs, args.batch_size, progress=False,
                            lr=DEFAULT_LR)
    ens = time.perf_counter() - t
    print(f"{label}, {args.epochs} epoch(s) of {rec['steps']} steps, seeds {args.seeds}, "
          f"{torch.get_num_threads()} threads")
    print(f"  one seed at a time (Trainer.fit): {' + '.join(f'{x:.1f}' for x in alone)} = {sum(alone):.1f} s")
    print(f"  one ensemble of {len(args.seeds)}: {ens:.1f} s   ratio ensemble / one at a time {ens / sum(alone):.2f}, "
          f"ensemble / one training {ens / (sum(alone) / len(alone)):.2f}")


if __name__ == "__main__":
    main()
