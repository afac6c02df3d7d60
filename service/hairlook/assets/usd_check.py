"""Can a render read this USD file? Run in a child process by the asset upload (hairlook.api.routes.assets), so
that a file that crashes usd-core costs the child only:

    python -m hairlook.assets.usd_check PATH LIMITS [ROOT ...]

Reads PATH as curves (a groom), then as a mesh, with the loaders a render uses, the limits of the service's
budget (LIMITS: a JSON object of hairlook.schema.limits.Budget's fields, as the service's Settings give them) and
an access policy limited to the ROOTs. Exit 0 when either reads it (or it holds several candidates, to be chosen with ``?prim=``); exit 3
with the loaders' errors on stdout ("; "-joined) when neither does; anything else (a crash, a signal) is the
reader failing on the file.
"""

from __future__ import annotations

import json
import sys

from hairlook.assets.access import AccessPolicy
from hairlook.assets.usd import read_usd_curves, read_usd_mesh
from hairlook.errors import AssetError
from hairlook.schema.limits import Budget

UNREADABLE = 3


def main(argv: list[str]) -> int:
    path, limits, roots = argv[0], Budget(**json.loads(argv[1])), argv[2:]
    policy = AccessPolicy.within(roots)
    errors = []
    for read in (read_usd_curves, read_usd_mesh):
        try:
            read(path, policy=policy, budget=limits.fresh())
            return 0
        except AssetError as e:
            if "select one with ?prim=" in str(e):
                return 0
            errors.append(str(e))
    print("; ".join(errors))
    return UNREADABLE


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
