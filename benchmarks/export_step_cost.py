"""Cost of the exported C ``step`` per sample: the NPID and the 64-coefficient extended NPID.

Exports ``npid`` and ``npid@y8+pva+coulomb+spline64`` (thesis' yd1 gains; the extended one with
non-zero tables and spline), builds each with ``cc -O2`` together with a small C driver that
runs ``init`` then ``step`` over a sampled yd1-like input for many samples (the inputs computed
before the clock starts, the commands summed so the loop is not optimised away), best of 5, and
prints µs per sample. Targets (issue 24): ≤ 2 µs for the NPID, ≤ 20 µs for the extended one;
the bench's budget is the 1.5 ms sample time.

    python benchmarks/export_step_cost.py
"""

from __future__ import annotations

import os
import subprocess
import tempfile

import jax
import numpy as np

DRIVER = r"""
#include <math.h>
#include <stdio.h>
#include <time.h>
#include "pneujax_NAME.h"
#define N 200000
static double meas[N][3], ref[N][4];
int main(void) {
    pneujax_NAME_gains g; pneujax_NAME_state s;
    double best = 1e30, acc = 0.0;
    int rep, k;
    pneujax_NAME_tuned_gains(&g);
    for (k = 0; k < N; k++) {
        double t = k * 1.5e-3, w = 2.0 * 3.141592653589793 * 0.1;
        ref[k][0] = 0.38 + 0.3 * sin(w * t); ref[k][1] = 0.3 * w * cos(w * t);
        ref[k][2] = -0.3 * w * w * sin(w * t); ref[k][3] = -0.3 * w * w * w * cos(w * t);
        meas[k][0] = ref[k][0] + 1e-3 * sin(3.0 * t);
        meas[k][1] = 2.0e5 + 3e4 * sin(w * t); meas[k][2] = 2.0e5 - 3e4 * sin(w * t);
    }
    for (rep = 0; rep < 5; rep++) {
        struct timespec a, b;
        double us;
        pneujax_NAME_init(&g, &s, meas[0], ref[0]);
        clock_gettime(CLOCK_MONOTONIC, &a);
        for (k = 0; k < N; k++) acc += pneujax_NAME_step(&g, &s, meas[k], ref[k]);
        clock_gettime(CLOCK_MONOTONIC, &b);
        us = ((b.tv_sec - a.tv_sec) * 1e9 + (b.tv_nsec - a.tv_nsec)) / 1e3 / N;
        if (us < best) best = us;
    }
    printf("%.4f %g\n", best, acc);
    return 0;
}
"""


def main() -> None:
    jax.config.update("jax_enable_x64", True)
    from pneujax.controllers import flatten_gains, reference_gains, replace_leaves
    from pneujax.export import export_controller
    from pneujax.export._verify import find_cc

    cc = find_cc()
    if cc is None:
        raise SystemExit("no C compiler")
    ext = "npid@y8+pva+coulomb+spline64"
    rng = np.random.default_rng(0)
    g_ext = reference_gains(ext, "yd1")
    vals = {p: np.asarray(v) * rng.uniform(0.8, 1.2, np.shape(v))
            for p, v in flatten_gains(g_ext).items() if p.startswith("base.table.")
            and np.ndim(v) == 1}  # fmt: skip
    vals["ff.spline"] = rng.uniform(-0.5, 0.5, 64)
    g_ext = replace_leaves(g_ext, vals)
    targets = {"npid": 2.0, ext: 20.0}
    gains = {"npid": reference_gains("npid", "yd1"), ext: g_ext}
    print(f"C step cost per sample (cc -O2, best of 5 x 200000 samples; {cc}):")
    for name, target in targets.items():
        m = export_controller(name, gains[name])
        d = tempfile.mkdtemp(prefix="pneujax_bench_")
        for f, text in m.files.items():
            with open(os.path.join(d, f), "w", encoding="utf-8") as fh:
                fh.write(text)
        with open(os.path.join(d, "driver.c"), "w", encoding="utf-8") as fh:
            fh.write(DRIVER.replace("NAME", m.name))
        exe = os.path.join(d, "bench")
        src = os.path.join(d, f"pneujax_{m.name}.c")
        cmd = [cc, "-std=c99", "-O2", "-D_POSIX_C_SOURCE=199309L", "-o", exe, src,
               os.path.join(d, "driver.c"), "-lm"]  # fmt: skip
        subprocess.run(cmd, check=True)
        us = float(
            subprocess.run([exe], check=True, capture_output=True, text=True).stdout.split()[0]
        )
        ok = "ok" if us <= target else "ABOVE TARGET"
        print(f"  {name:32s} {us:8.3f} us/sample  (target <= {target:g} us: {ok}; "
              f"{us / 1500:.2e} of the 1.5 ms budget)")  # fmt: skip


if __name__ == "__main__":
    main()
