"""Write several output files slowly, piece by piece (for the kill fuzz, bench/killfuzz.py).

The run takes a seeded time between `min_s` and `max_s` seconds, spread over its writes: each
piece of the `pieces/` folder is written in two halves with a pause between, then `index.json`
and `text.txt`. A SIGKILL at a random moment so lands in the middle of a file, between files, or
while the engine publishes them. The content depends only on the input and the run seed.
"""

import hashlib
import json
import time

from pydantic import Field

from pipeline import Context, Params, stage


class BurstParams(Params):
    files: int = Field(4, ge=1, description="files in pieces/")
    kib: int = Field(64, ge=1, description="size of each piece, KiB")
    min_s: float = Field(0.05, ge=0, description="shortest run, seconds")
    max_s: float = Field(0.3, ge=0, description="longest run, seconds")


@stage(inputs={"data": "source.data"},
       outputs={"pieces": "pieces/", "index": "index.json", "text": "text.txt"},
       params=BurstParams)
def burst(ctx: Context[BurstParams]) -> None:
    p = ctx.params
    text = ctx.inputs["data"].read_bytes()
    pause = float(ctx.rng.uniform(p.min_s, max(p.min_s, p.max_s))) / (2 * p.files + 1)
    index = {}
    for i in range(p.files):
        seed = hashlib.blake2b(text + f"{ctx.seed}:{i}".encode()).digest()
        data = (seed * (p.kib * 1024 // len(seed) + 1))[: p.kib * 1024]
        with (ctx.outputs["pieces"] / f"piece{i}.bin").open("wb") as f:
            f.write(data[: len(data) // 2])
            f.flush()
            time.sleep(pause)
            f.write(data[len(data) // 2 :])
        index[f"piece{i}.bin"] = hashlib.blake2b(data).hexdigest()
        time.sleep(pause)
    ctx.outputs["index"].write_text(json.dumps(index, sort_keys=True))
    time.sleep(pause)
    ctx.outputs["text"].write_bytes(text + hashlib.blake2b(json.dumps(index).encode())
                                    .hexdigest().encode() + b"\n")
