"""do-mpc's ``Trainer`` epoch as do-mpc ships it against pimpcs's use of it
(``pimpcs.peers.dompc.trainer``: the rows of a batch fetched at once, no torch device mode).

    python benchmarks/bench_dompc_trainer.py [--rows 81900] [--epochs 5]

Prints JSON: seconds per epoch (training and validation passes) of each on ``--rows`` random
rows of D's shape (6 states, 2 inputs; do-mpc's 80/20 split, batches of 1,000, pimpcs's
312-parameter network), their ratio, and whether the two trained the same weights from the
same seeds (they must: the batches are the same). Wall-clock on this machine: compare within
one run.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def epoch_seconds(make, d, system, expert, epochs: int) -> tuple[float, list[torch.Tensor]]:
    from pimpcs.peers import common, dompc

    with tempfile.TemporaryDirectory() as w:
        work = Path(w)
        dompc.write_dataset(d, system, work)
        st = dompc.DoMPCSettings(n_hidden_layers=3, n_neurons=10, act_fn="sigmoid")
        a = dompc.approx_mpc(dompc.mpc(system, expert, setup=False), st,
                             common.state_box(system, None, None), seed=0)  # fmt: skip
        t = make(a)
        t.settings.dataset_name = dompc.DATASET
        t.settings.data_dir = str(work / "sampling")
        t.settings.results_dir = str(work / "training")
        t.settings.n_epochs = epochs
        t.setup()  # do-mpc's: sets the default device (a torch function mode)
        if make is dompc.trainer:
            torch.set_default_device(None)  # as pimpcs.peers.dompc._train does
        t.generator.manual_seed(0)
        with contextlib.redirect_stdout(io.StringIO()):
            train, val, optimizer = t.load_data()
        t0 = time.perf_counter()
        for _ in range(epochs):
            t.train_epoch(optimizer, train)
            t.validation_epoch(val)
        seconds = (time.perf_counter() - t0) / epochs
        torch.set_default_device(None)
        return seconds, [p.detach().clone() for p in a.net.parameters()]


def main() -> None:
    from do_mpc.approximateMPC import Trainer

    from pimpcs.expert.data import Dataset
    from pimpcs.expert.mpc import MPCSettings
    from pimpcs.peers import dompc
    from pimpcs.systems.planar_quadrotor import PlanarQuadrotor

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=81_900)
    ap.add_argument("--epochs", type=int, default=5)
    a = ap.parse_args()
    system = PlanarQuadrotor()
    expert = MPCSettings().for_system(system)
    rng = np.random.default_rng(0)
    n = a.rows - a.rows % 10
    s = rng.normal(size=(n, system.nx)) * 0.3
    d = Dataset(s, rng.normal(size=(n, system.nu)) * 0.5, s,
                np.repeat(np.arange(n // 10), 10), np.tile(np.arange(10), n // 10))  # fmt: skip
    shipped, w0 = epoch_seconds(Trainer, d, system, expert, a.epochs)
    ours, w1 = epoch_seconds(dompc.trainer, d, system, expert, a.epochs)
    print(json.dumps({
        "rows": n, "epochs": a.epochs,
        "do_mpc_s_per_epoch": round(shipped, 4),
        "pimpcs_s_per_epoch": round(ours, 4),
        "speedup": round(shipped / ours, 2),
        "same_weights": all(torch.equal(x, y) for x, y in zip(w0, w1)),
    }, indent=2))  # fmt: skip


if __name__ == "__main__":
    main()
