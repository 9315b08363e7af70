"""PRO on a dataset it never saw: risk, termination and value quality per checkpoint.

A recipe's PRO is scored on its own held-out episodes, which hold as few failures as its data (10 %
injected failures: one or two failed episodes among 20). This probe scores it on a separately
collected dataset, e.g. 40 pick_place episodes with half of them injecting a failure on diagnosis
seeds:

    cortex collect --task pick_place --embodiment single_ur --episodes 40 --failure-rate 0.5 \\
        --seed 60100 --time-limit 20 --out runs/pro_eval_pp
    python benchmarks/probes/pro_heldout.py --pro runs/r13/pro runs/d8/pro --data runs/pro_eval_pp

The latents come from the encoder the PRO checkpoint holds, on inputs normalised with the
statistics it was pretrained with; every episode of ``--data`` is scored
(:func:`cortex_sdk.training.evaluate_pro`: ``termination_auroc_decided`` ranks only the windows
whose outcome is visible).
"""

from __future__ import annotations

import argparse
import json

from cortex_sdk.training import evaluate_pro, load_model
from cortex_sdk.training.data import TrainingData
from cortex_sdk.training.stages import _normalization, encode_frames


def score(pro_dir: str, data: str) -> dict:
    model, c = load_model(pro_dir)
    td = TrainingData(data, model.config, 0.0, 0, normalization=_normalization(c))
    episodes = list(range(td.reader.num_episodes))
    failed = sum(1 for e in td.reader.episodes if e.get("success") is False)
    return {"pro": pro_dir, "data": data, "episodes": len(episodes), "failed_episodes": failed,
            **evaluate_pro(model.pro, encode_frames(model, model.config, td, episodes), td, episodes)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pro", nargs="+", required=True, help="PRO (or finetuned) checkpoint directories")
    parser.add_argument("--data", required=True, help="a dataset none of them was trained on")
    args = parser.parse_args()
    for pro_dir in args.pro:
        print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in score(pro_dir, args.data).items()}))


if __name__ == "__main__":
    main()
