"""Training: one loop (`loop.run_stage`) and one spec per stage (`stage1.Stage1`, ...) that declares only what
differs: its inputs, the parameters it trains and their learning rates, its losses, whether it densifies."""
