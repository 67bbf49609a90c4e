"""``formation-marl convert``: an SB3 ``.zip`` or an RLlib checkpoint as a ``.pt`` checkpoint,
the format that loads without running code.

    formation-marl convert runs/ppo/model.zip --out ppo.pt
    formation-marl convert runs/rllib/checkpoint --out rllib.pt --allow-pickle

An SB3 PPO model (``MlpPolicy``) is read as data (:mod:`baselines.sb3_files`), its
``VecNormalize`` statistics beside it becoming the checkpoint's normaliser; no flag is needed.
The ``.pt`` checkpoint holds no observation clip and no action clip: it acts as the model
wherever the normalised observations stay within ``clip_obs`` (printed) and the task's action
box is the model's (the env clips actions into its own box). An RLlib checkpoint is restored
by RLlib, which unpickles it, so it is converted only with ``--allow-pickle`` (for your own
checkpoints) and needs Ray. The output is written atomically; an existing file is kept unless
``--force``. Exit codes: 0 on success, 2 for a usage error or a file that cannot be converted.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Sequence

from baselines.checkpoints import (
    RLLIB_POLICY_METADATA,
    PolicyLoadError,
    find_vecnormalize,
    is_rllib_checkpoint,
    save_mlp_checkpoint,
)
from baselines.networks import build_mlp
from baselines.sb3_files import read_sb3_actor, read_vecnormalize
from train.rllib.trainer import export_policy, load_rllib_module

__all__ = ["run_convert"]


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="formation-marl convert", description=__doc__.split("\n\n")[0])
    parser.add_argument("source", metavar="SOURCE", help="an SB3 PPO .zip, or an RLlib checkpoint folder")
    parser.add_argument("--out", required=True, metavar="FILE.pt", help="the .pt checkpoint to write")
    parser.add_argument("--vecnormalize", metavar="FILE.pkl",
                        help="the SB3 model's VecNormalize statistics (default: the file saved beside the .zip)")
    parser.add_argument("--allow-pickle", action="store_true",
                        help="restore an RLlib checkpoint with RLlib, which unpickles it and so may run code stored "
                             "in it: only for your own checkpoints")
    parser.add_argument("--force", action="store_true", help="replace an existing --out file")
    return parser


def _convert_sb3(source: str, out: str, vecnormalize: str | None) -> str:
    actor = read_sb3_actor(source)
    statistics_path = vecnormalize or find_vecnormalize(source)
    statistics = None if statistics_path is None else read_vecnormalize(statistics_path, actor.obs_dim)
    if statistics is None and actor.needs_vecnormalize:
        raise PolicyLoadError(f"cannot convert {source}: the model was trained on VecNormalize-normalised observations "
                              "and no statistics file is beside it; pass --vecnormalize FILE.pkl")
    network = build_mlp(actor.obs_dim, actor.hidden_sizes, actor.activation)
    network.load_state_dict(actor.state_dict)
    normalised = statistics is not None and statistics.norm_obs
    extra = {"algorithm": "sb3-ppo", "converted_from": os.path.basename(source),
             "action_low": actor.action_low.tolist(), "action_high": actor.action_high.tolist()}
    if normalised:
        extra["clip_obs"] = statistics.clip_obs
    save_mlp_checkpoint(out, network, actor.obs_dim, actor.hidden_sizes, actor.activation,
                        obs_mean=statistics.mean if normalised else None,
                        obs_std=statistics.divisor if normalised else None, extra=extra)
    clip = f"; the model clipped normalised observations at ±{statistics.clip_obs:g}, the .pt does not" if normalised else ""
    return (f"wrote {out}: SB3 PPO {actor.hidden_sizes} {actor.activation}, "
            f"{'with' if normalised else 'without'} VecNormalize statistics{clip}")


def _convert_rllib(source: str, out: str) -> str:
    try:
        module = load_rllib_module(source)
    except ImportError:
        raise PolicyLoadError(f"cannot convert {source}: an RLlib checkpoint needs Ray RLlib "
                              "(pip install -e '.[rllib]')") from None
    except Exception as error:  # RLlib raises many types for a damaged checkpoint
        raise PolicyLoadError(f"cannot convert {source}: {type(error).__name__}: {error}") from None
    with open(os.path.join(source, RLLIB_POLICY_METADATA), encoding="utf-8") as handle:
        run = json.load(handle)
    export_policy(module, out, run, {"converted_from": os.path.basename(os.path.abspath(source))})
    return f"wrote {out}: the shared policy of the RLlib checkpoint {source}"


def run_convert(argv: Sequence[str]) -> int:
    """``formation-marl convert``; returns the exit code."""
    parser = _parser()
    args = parser.parse_args(list(argv))
    if not args.out.endswith(".pt"):
        parser.error(f"argument --out: must name a .pt file, got {args.out!r}")
    if os.path.exists(args.out) and not args.force:
        parser.error(f"argument --out: {args.out} exists; pass --force to replace it")
    try:
        if os.path.isdir(args.source) and is_rllib_checkpoint(args.source):
            if not args.allow_pickle:
                raise PolicyLoadError(
                    f"cannot convert {args.source}: RLlib restores a checkpoint by unpickling it, which may run code "
                    "stored in it; pass --allow-pickle if the checkpoint is your own")
            message = _convert_rllib(args.source, args.out)
        elif args.source.endswith(".zip") and os.path.isfile(args.source):
            message = _convert_sb3(args.source, args.out, args.vecnormalize)
        else:
            raise PolicyLoadError(f"cannot convert {args.source}: expected an SB3 .zip file or an RLlib checkpoint "
                                  f"folder (with rllib_checkpoint.json and {RLLIB_POLICY_METADATA})")
    except PolicyLoadError as error:
        print(f"formation-marl convert: error: {error}", file=sys.stderr)
        return 2
    print(message)
    return 0
