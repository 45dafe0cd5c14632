"""The HPIPM binding's former name, kept for scripts and the commands in README and .ci/run:
`import hpipm_qp` gives the module `mpc_core.hpipm` itself (one module, so patches and caches are
shared), and `python hpipm_qp.py --fetch` is `python -m mpc_core.hpipm --fetch`."""

import sys

from mpc_core import hpipm

if __name__ == "__main__":
    hpipm.main()
else:
    sys.modules[__name__] = hpipm
