"""Throughput of umbrella windows in one batch.

Run:  python benchmarks/umbrella_batch.py [--level 4] [--batches 1 4 8 16] [--steps 50] [--host-devices N]

For each batch size W it builds W single-particle windows (R_p = 0.3 outside)
and times one jitted block of `--steps` steps over the batch (warm-up first,
compile time apart, `block_until_ready`, median of `--repeats`), for the
Euler and FIRE routes and both batchings of `umbrella.run_windows`
(``map``: the windows one after another, the CPU default; ``vmap``). With
``--host-devices N`` (it sets ``XLA_FLAGS=--xla_force_host_platform_device_count=N``
before JAX starts, as ``jaxvesicle landscape --devices cores`` does) every batch
whose W is a multiple of N is sharded over the N host devices; the lone window
runs on one of them. It prints the wall time per window-step and its ratio
to the lone window (W = 1) measured in the same run: batching pays when the
ratio is below 1.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--level", type=int, default=4)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 4, 8, 16])
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--host-devices", type=int, default=None,
                    help="split the CPU into this many XLA devices (default: as XLA_FLAGS says, usually 1)")
    a = ap.parse_args(argv)
    if a.host_devices is not None and a.host_devices < 1:
        raise SystemExit(f"--host-devices must be >= 1, got {a.host_devices}")
    import jax  # the CPU backend reads XLA_FLAGS when it starts, at the first device query below
    import jax.numpy as jnp

    from jaxvesicle import engine, integrators as I
    from jaxvesicle import umbrella as U

    if a.host_devices is not None:
        os.environ["XLA_FLAGS"] = U.xla_flags_with_host_devices(os.environ.get("XLA_FLAGS", ""), a.host_devices)
        if len(jax.devices()) != a.host_devices:
            raise SystemExit(f"--host-devices {a.host_devices}: JAX started with {len(jax.devices())} devices")
    print(f"jax {jax.__version__}, backend {jax.default_backend()}, devices {jax.devices()}, "
          f"cores {U.cpu_core_count()}, level {a.level}, {a.steps} steps per block")
    print("| route | batching | W | compile_s | block_ms | ms per window-step | ratio to W=1 |")
    print("|---|---|---:|---:|---:|---:|---:|")
    devs = tuple(jax.devices())
    for route, batching in [(r, bt) for r in ("euler", "fire") for bt in ("map", "vmap")]:
        base = None
        for W in a.batches:
            b = U.single_particle_windows([0.1 + 0.8 * i / max(W - 1, 1) for i in range(W)], level=a.level,
                                              start="touching")
            shard = len(devs) > 1 and W % len(devs) == 0
            integ = I.route(route)
            block = engine.batched_block(integ, a.steps, b.terms, batching=batching, devices=devs if shard else None)
            carry = jax.vmap(integ.init)(b.state, b.params)
            faces, params = jnp.asarray(b.faces), b.params
            if shard:
                place = engine.window_placer(devs, W)
                carry, faces, params = place(carry), place(faces), place(params)
            t0 = time.perf_counter()
            carry, st = block(carry, faces, params)
            jax.block_until_ready(st.energies)
            compile_s = time.perf_counter() - t0
            ts = []
            for _ in range(a.repeats):
                t0 = time.perf_counter()
                carry, st = block(carry, faces, params)
                jax.block_until_ready(st.energies)
                ts.append(time.perf_counter() - t0)
            med = statistics.median(ts)
            per = med / (W * a.steps)
            base = per if W == 1 else base
            ratio = f"{per / base:.2f}" if base else "n/a"
            how = f"{batching} over {len(devs)} devices" if shard else batching
            print(f"| {route} | {how} | {W} | {compile_s:.2f} | {1e3 * med:.1f} | {1e3 * per:.3f} | {ratio} |",
                  flush=True)


if __name__ == "__main__":
    main()
