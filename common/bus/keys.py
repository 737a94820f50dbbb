"""Every Zenoh key expression of the service, in one place. All live under `bher/<run>/`.

| key                              | kind                 | who serves / publishes            |
|----------------------------------|----------------------|-----------------------------------|
| replay/insert/<actor>            | queryable            | replay (actor <actor> queries)    |
| replay/sample                    | queryable            | replay (the learner queries)      |
| replay/stats                     | queryable            | replay (anyone)                   |
| weights/policy                   | publisher, queryable | learner: actor network + normalizer |
| weights/policy/<part>            | publisher, queryable | learner: trunk + normalizer; a head |
| weights/critic                   | publisher, queryable | learner: critic network           |
| metrics/<who>                    | publisher            | every component; `bher run` gathers |
| control                          | publisher            | learner or `bher run`: stop       |
| alive/<role>/<id>                | liveliness token     | every component                   |
"""

from __future__ import annotations

import re
from dataclasses import dataclass

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
ROLES = ("replay", "learner", "actor", "evaluator", "run")


NAME_RULE = ("1-64 characters of A-Z a-z 0-9 _ . -, the first a letter or digit "
             f"({_NAME.pattern})")


def is_name(value: object) -> bool:
    """Run names and ids become key chunks: no '/', '*', '$', '?', '#' or spaces."""
    return isinstance(value, str) and _NAME.fullmatch(value) is not None


def check_name(value: str, what: str) -> str:
    if not is_name(value):
        raise ValueError(f"{what} {value!r} must match {_NAME.pattern} (letters, digits, _ . -)")
    return value


@dataclass(frozen=True)
class Keys:
    run: str

    def __post_init__(self) -> None:
        check_name(self.run, "run name")

    @property
    def root(self) -> str:
        return f"bher/{self.run}"

    def insert(self, actor: str) -> str:
        """Where actor `actor` inserts: the replay takes the actor's id from this key, so a
        router that authenticates each actor can tie the id to its login (deploy/README.md)."""
        return f"{self.root}/replay/insert/{check_name(actor, 'actor id')}"

    @property
    def all_inserts(self) -> str:
        return f"{self.root}/replay/insert/*"

    @property
    def sample(self) -> str:
        return f"{self.root}/replay/sample"

    @property
    def stats(self) -> str:
        return f"{self.root}/replay/stats"

    @property
    def policy_weights(self) -> str:
        return f"{self.root}/weights/policy"

    def policy_part(self, part: str) -> str:
        """One part of the policy (the trunk, or one head: `messages.TRUNK`, `head_part`)."""
        return f"{self.root}/weights/policy/{part}"

    @property
    def critic_weights(self) -> str:
        return f"{self.root}/weights/critic"

    def metrics(self, who: str) -> str:
        return f"{self.root}/metrics/{check_name(who, 'metrics source')}"

    @property
    def all_metrics(self) -> str:
        return f"{self.root}/metrics/*"

    @property
    def control(self) -> str:
        return f"{self.root}/control"

    def alive(self, role: str, ident: str) -> str:
        if role not in ROLES:
            raise ValueError(f"unknown role {role!r}; known: {', '.join(ROLES)}")
        return f"{self.root}/alive/{role}/{check_name(ident, 'id')}"

    def all_alive(self, role: str = "*") -> str:
        return f"{self.root}/alive/{role}/*"
