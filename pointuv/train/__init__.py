"""Generic training of any `Method` stage.

loop.py         train_stage(method, stage, dataset, out_dir, ...) -> checkpoint path
checkpoint.py   checkpoint format, safe loading, compatibility checks, run-folder lookup
ema.py          exponential moving average of the weights (what sampling uses)
lr.py           cyclic cosine annealing with warm restarts, stepped every step
distributed.py  torchrun / DDP helpers (nccl on CUDA, gloo on CPU)
seeds.py        seed derivation from integers and shape ids, never from iteration order
"""
