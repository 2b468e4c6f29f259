"""Per-identity access control for a farm's router, from the users it authenticates (pure).

Zenoh's access control matches key expressions, with no way to say "the key
chunk that names this credential", so every identity needs rules of its own.
``stackcause router`` adds them at start-up from the user names in the
router's password file (``transport/auth/usrpwd/dictionary_file``), so adding a
machine is one line there (``deploy/make-dev-ca.sh OUTDIR --worker NAME`` writes
it, with the certificate) and a restart of the router:

- ``worker-NAME`` (certificate common name ``stackcause-worker-NAME``): may
  declare liveliness tokens only under ``stackcause/workers/NAME/``, serve and
  answer only ``stackcause/workers/NAME/*/jobs``, and hear only
  ``stackcause/workers/NAME/*/cancel``. It cannot announce itself as, evict,
  intercept or answer for another machine.
- ``client-NAME`` (``stackcause-client-NAME``): may ask the API only on keys
  ending in ``/NAME`` (``stackcause/api/v1/<query>/NAME``), which the
  coordinator takes as the client's identity for its fair share.

The shared roles (the coordinator, the anonymous ``client``) are written in the
router's file itself (deploy/router.json5).
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any, Iterable

from .errors import InvalidInput
from .protocol import valid_name

WORKER_PREFIX = "worker-"
CLIENT_PREFIX = "client-"


def users_of(dictionary_file: str | Path) -> list[str]:
    """User names of a zenoh ``user:password`` file, in order."""
    users = []
    for n, line in enumerate(Path(dictionary_file).read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        user, sep, _ = line.partition(":")
        if not sep or not user:
            raise InvalidInput(f"{dictionary_file}:{n}: expected user:password", field="dictionary_file")
        users.append(user)
    return users


def _worker_rules(name: str) -> list[dict[str, Any]]:
    base = f"stackcause/workers/{name}"
    return [
        {"id": f"worker-{name}-announce", "permission": "allow", "flows": ["ingress"],
         "messages": ["liveliness_token"], "key_exprs": [f"{base}/*/*/*"]},
        {"id": f"worker-{name}-serve-jobs", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_queryable", "reply"], "key_exprs": [f"{base}/*/jobs"]},
        {"id": f"worker-{name}-jobs", "permission": "allow", "flows": ["egress"],
         "messages": ["query"], "key_exprs": [f"{base}/*/jobs"]},
        {"id": f"worker-{name}-listen-cancel", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_subscriber"], "key_exprs": [f"{base}/*/cancel"]},
        {"id": f"worker-{name}-cancels", "permission": "allow", "flows": ["egress"],
         "messages": ["put"], "key_exprs": [f"{base}/*/cancel"]},
    ]


def _client_rules(name: str) -> list[dict[str, Any]]:
    return [
        {"id": f"client-{name}-ask", "permission": "allow", "flows": ["ingress"],
         "messages": ["query"], "key_exprs": [f"stackcause/api/v1/*/{name}"]},
        {"id": f"client-{name}-answers", "permission": "allow", "flows": ["egress"],
         "messages": ["reply"], "key_exprs": [f"stackcause/api/v1/*/{name}"]},
    ]


def identities(users: Iterable[str]) -> dict[str, list[str]]:
    """``{"workers": [...], "clients": [...]}``: the names of the per-machine and per-client users."""
    out: dict[str, list[str]] = {"workers": [], "clients": []}
    for user in users:
        for prefix, kind in ((WORKER_PREFIX, "workers"), (CLIENT_PREFIX, "clients")):
            if user.startswith(prefix):
                name = user[len(prefix):]
                if not valid_name(name):
                    raise InvalidInput(f"user {user!r}: the name after {prefix!r} must be 1..64 of A-Z a-z 0-9 _ . -",
                                       field="dictionary_file")
                if name not in out[kind]:
                    out[kind].append(name)
    return out


def expand_access_control(access_control: dict[str, Any], users: Iterable[str]) -> dict[str, Any]:
    """``access_control`` with a subject, rules and a policy for every ``worker-NAME`` and ``client-NAME`` user."""
    acl = copy.deepcopy(access_control)
    rules, subjects, policies = (acl.setdefault(k, []) for k in ("rules", "subjects", "policies"))
    taken = {r.get("id") for r in rules} | {s.get("id") for s in subjects} | {p.get("id") for p in policies}
    found = identities(users)
    for kind, make_rules, role in (("workers", _worker_rules, "worker"), ("clients", _client_rules, "client")):
        for name in found[kind]:
            ident = f"{role}-{name}"
            if ident in taken:
                continue  # written by hand in the file: that wins
            new_rules = make_rules(name)
            rules.extend(new_rules)
            subjects.append({"id": ident, "cert_common_names": [f"stackcause-{ident}"], "usernames": [ident]})
            policies.append({"id": ident, "subjects": [ident], "rules": [r["id"] for r in new_rules]})
            taken.add(ident)
    return acl
