#!/usr/bin/env python3
"""Export the model of a resumable training state (train.py's OUT.resume.pt) as a DINO-style
checkpoint `{'model': state_dict}` the converter and gaze_detr_ref.load_checkpoint read: the
train-time BatchNorm2d tensors become the FrozenBatchNorm2d buffers (num_batches_tracked dropped),
exactly as train.py's own export at the end of a run. Lets a run be evaluated while it trains.

Usage: python export_resume.py STATE.pt OUT.pth
"""
import sys

import torch


def main():
    if len(sys.argv) != 3:
        raise SystemExit(__doc__)
    rs = torch.load(sys.argv[1], weights_only=False)
    sd = {k: v.detach().float().clone() if v.is_floating_point() else v.clone()
          for k, v in rs["model"].items() if not k.endswith("num_batches_tracked")}
    args = dict(rs["args"], steps_done=rs["step"], train_seconds=round(rs["train_seconds"], 1),
                paqi_from_step=rs["paqi_from_step"], lr_drop_step=rs["lr_drop_step"], exported_from=sys.argv[1])
    torch.save({"model": sd, "epoch": rs["step"], "args": args}, sys.argv[2])
    print(f"{sys.argv[2]}: step {rs['step']}, {rs['train_seconds'] / 60:.1f} min trained")


if __name__ == "__main__":
    main()
