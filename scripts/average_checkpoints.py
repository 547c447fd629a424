"""Average safetensors checkpoints of one network, tensor by tensor.

Used to make the shipped tunnel weights (models/tunnel/README.md): the
mean of several late checkpoints of DQN runs that started from the same
weights (stochastic weight averaging over checkpoints). The checkpoints
must have the same keys, shapes and dtypes; the output is float32.

    python scripts/average_checkpoints.py OUT.safetensors IN1.safetensors IN2.safetensors ...

Needs numpy and safetensors (pip), nothing else.
"""

import sys

import numpy as np
from safetensors.numpy import load_file, save_file


def main() -> None:
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    out, files = sys.argv[1], sys.argv[2:]
    tensors = [load_file(f) for f in files]
    keys = set(tensors[0])
    for f, t in zip(files, tensors):
        if set(t) != keys:
            sys.exit(f"{f}: keys differ from {files[0]}: {sorted(set(t) ^ keys)}")
        for k in keys:
            if t[k].shape != tensors[0][k].shape:
                sys.exit(f"{f}: {k} is {t[k].shape}, {files[0]} has {tensors[0][k].shape}")
    mean = {k: np.mean([t[k].astype(np.float64) for t in tensors], axis=0).astype(np.float32)
            for k in sorted(keys)}
    save_file(mean, out)
    print(f"wrote {out}: the mean of {len(files)} checkpoints, {len(keys)} tensors")


if __name__ == "__main__":
    main()
