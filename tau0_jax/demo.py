"""`make demo`: the main job on the embedded default.

Until the end-to-end demo lands this runs the smallest real end-to-end thing that exists:
build a tiny model's parameters directly into their shardings on the 2-device CPU mesh and
print the mesh, the shardings and the parameter count.
"""

from __future__ import annotations

import os
import sys


def main() -> int:
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = (flags + " --xla_force_host_platform_device_count=2").strip()
    from tau0_jax import cli
    from tau0_jax.models import registry

    model = "wan" if "wan" in registry.MODELS else "mlp"
    return cli.main(["mesh", "--model", model, "--preset", "tiny", "--fsdp", "2", "--max-rows", "0"])


if __name__ == "__main__":
    sys.exit(main())
