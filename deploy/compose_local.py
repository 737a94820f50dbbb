"""Read docker-compose.yml (and override files) as docker compose does, without Docker.

The tests use it to start every service's command as written there, as local processes: the
variables of .env (the shell's win), `${VAR}`, `${VAR:-default}`, `${VAR-default}`,
`${VAR:?message}`, `${VAR?message}` and `$$`, YAML merge keys (`<<: *anchor`), and the merge
rules of `-f base.yml -f override.yml` that these files use (mappings merged, `environment`
merged by name, `volumes` by target path, `command` and other values replaced).

    python deploy/compose_local.py [-f FILE ...]   prints each service's command and environment
"""

from __future__ import annotations

import argparse
import os
import re
import shlex
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

HERE = Path(__file__).resolve().parent
_VAR = re.compile(r"\$(?:(\$)|\{([A-Za-z_][A-Za-z0-9_]*)(?:(:?[-?])([^}]*))?\}"
                  r"|([A-Za-z_][A-Za-z0-9_]*))")


class InterpolationError(ValueError):
    pass


def read_dotenv(path: Path) -> dict[str, str]:
    """KEY=VALUE lines; '#' comments, blank lines, optional quotes around the value."""
    out: dict[str, str] = {}
    if not path.exists():
        return out
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        key, sep, value = line.partition("=")
        if not sep:
            raise InterpolationError(f"{path}: not KEY=VALUE: {raw!r}")
        value = value.strip()
        if len(value) >= 2 and value[0] == value[-1] and value[0] in "'\"":
            value = value[1:-1]
        out[key.strip()] = value
    return out


def interpolate(value: Any, variables: Mapping[str, str]) -> Any:
    if isinstance(value, str):
        def sub(m: re.Match[str]) -> str:
            if m.group(1):
                return "$"
            name = m.group(2) or m.group(5)
            op, arg = m.group(3), m.group(4) or ""
            have = variables.get(name)
            unset = have is None or (have == "" and op is not None and op.startswith(":"))
            if op in ("-", ":-"):
                return arg if unset else str(have)
            if op in ("?", ":?"):
                if unset:
                    raise InterpolationError(f"required variable {name} is missing: {arg}")
                return str(have)
            return "" if have is None else str(have)

        return _VAR.sub(sub, value)
    if isinstance(value, list):
        return [interpolate(v, variables) for v in value]
    if isinstance(value, dict):
        return {k: interpolate(v, variables) for k, v in value.items()}
    return value


def environment(service: Mapping[str, Any]) -> dict[str, str]:
    env = service.get("environment") or {}
    if isinstance(env, list):
        pairs = [item.partition("=") for item in env]
        return {k: v for k, _, v in pairs}
    return {k: "" if v is None else str(v) for k, v in env.items()}


def volumes(service: Mapping[str, Any]) -> list[tuple[str, str]]:
    """(source, target) of each volume in the short syntax SOURCE:TARGET[:MODE]."""
    out = []
    for v in service.get("volumes") or []:
        if isinstance(v, dict):
            out.append((str(v.get("source", "")), str(v["target"])))
        else:
            parts = str(v).split(":")
            out.append((parts[0], parts[1]) if len(parts) > 1 else ("", parts[0]))
    return out


def command(service: Mapping[str, Any]) -> list[str]:
    cmd = service.get("command") or []
    return shlex.split(cmd) if isinstance(cmd, str) else [str(c) for c in cmd]


def _merge_service(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if key == "environment":
            out[key] = {**environment(base), **environment(over)}
        elif key == "volumes":
            merged = {target: v for v, (_, target) in zip(base.get("volumes") or [],
                                                           volumes(base), strict=True)}
            for v, (_, target) in zip(value, volumes(over), strict=True):
                merged[target] = v
            out[key] = list(merged.values())
        elif isinstance(value, dict) and isinstance(base.get(key), dict):
            out[key] = {**base[key], **value}
        else:
            out[key] = value
    return out


def load(files: list[Path] | None = None, variables: Mapping[str, str] | None = None,
         env_files: list[Path] | None = None) -> dict[str, Any]:
    """The merged, interpolated project: {'services': {...}, 'volumes': {...}, ...}.

    Variables: the env files (default: .env beside the first file), then `variables` (or
    os.environ when None) over them, as docker compose does with the shell's variables.
    """
    files = files or [HERE / "docker-compose.yml"]
    env_files = env_files if env_files is not None else [files[0].parent / ".env"]
    values: dict[str, str] = {}
    for path in env_files:
        values.update(read_dotenv(path))
    values.update(os.environ if variables is None else variables)
    project: dict[str, Any] = {}
    for path in files:
        doc = yaml.safe_load(path.read_text()) or {}
        doc = {k: v for k, v in doc.items() if not str(k).startswith("x-")}
        doc = interpolate(doc, values)
        for key, value in doc.items():
            if key == "services":
                services = project.setdefault("services", {})
                for name, svc in value.items():
                    services[name] = _merge_service(services.get(name, {}), svc or {})
            elif isinstance(value, dict) and isinstance(project.get(key), dict):
                project[key] = {**project[key], **value}
            else:
                project[key] = value
    return project


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("-f", "--file", action="append", type=Path, default=None)
    p.add_argument("--env-file", action="append", type=Path, default=None)
    args = p.parse_args(argv)
    project = load(args.file, env_files=args.env_file)
    for name, svc in project["services"].items():
        env = " ".join(f"{k}={'***' if 'PASSWORD' in k else v}"
                       for k, v in environment(svc).items())
        print(f"{name}: {env + ' ' if env else ''}{shlex.join(command(svc))}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
