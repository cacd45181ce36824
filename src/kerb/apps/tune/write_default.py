"""Write a configuration found by ``kerb tune`` as the tuned default of (algo, env) in
``kerb/apps/defaults/<env>.yaml``, in place of the algorithm's entry and nothing else (the
file's comments, its other entries and their anchors stay as they are)."""

from __future__ import annotations

import re
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from kerb.errors import ConfigError
from kerb.fileio import atomic_write_text


def defaults_file(env_id: str) -> Path:
    """The tuned-defaults file of ``env_id`` (it may not exist yet)."""
    from kerb.apps import defaults

    return Path(str(resources.files(defaults.__name__))) / (env_id.removeprefix("kerb/") + ".yaml")


class _Dumper(yaml.SafeDumper):
    """Mappings as blocks, lists inline (``hidden: [64, 64]``), as the defaults files are."""


_Dumper.add_representer(
    list, lambda d, v: d.represent_sequence("tag:yaml.org,2002:seq", v, flow_style=True)
)


def dump_entry(algo: str, entry: dict[str, Any]) -> str:
    """``{algo: entry}`` as YAML in the layout of the defaults files."""
    return yaml.dump({algo: entry}, Dumper=_Dumper, sort_keys=False, default_flow_style=False)


def _record_path(search_record: Path, near: Path) -> str:
    """The search record's path as the entry names it: relative to the repository that holds
    the defaults file when it lies inside it, else absolute."""
    record = search_record.resolve()
    for root in near.resolve().parents:
        if (root / ".git").exists():
            if record.is_relative_to(root):
                return str(record.relative_to(root))
            break
    return str(record)


def _entry_span(lines: list[str], algo: str) -> tuple[int, int] | None:
    """[start, end) of ``algo``'s entry under ``algos:`` (two-space indent), or None."""
    start = next((i for i, line in enumerate(lines) if line.rstrip() == f"  {algo}:"), None)
    if start is None:
        return None
    end = start + 1
    while end < len(lines) and (not lines[end].strip() or lines[end].startswith("    ")):
        end += 1
    while end > start + 1 and not lines[end - 1].strip():
        end -= 1
    return start, end


def write_tuned_default(
    algo: str, env_id: str, entry: dict[str, Any], search_record: Path, path: Path | None = None
) -> Path:
    """Replace ``algo``'s entry of ``env_id``'s tuned defaults with ``entry`` (steps, train,
    env, agent) and ``search``: the path of the search's record. The entry's ``evidence`` is
    dropped: it measured the old configuration (run the benchmark and name the new result).
    ConfigError when the old entry defines a YAML anchor that another entry uses."""
    from kerb.apps import defaults

    path = path or defaults_file(env_id)
    new = {**entry, "search": _record_path(search_record, path)}
    block = dump_entry(algo, new)
    block_lines = ["  " + line + "\n" for line in block.splitlines()]
    if not path.exists():
        text = f"recommended: {algo}\nalgos:\n" + "".join(block_lines)
    else:
        lines = path.read_text().splitlines(keepends=True)
        span = _entry_span(lines, algo)
        if span is None:
            lines = [*lines, *block_lines]
        else:
            old = "".join(lines[span[0] : span[1]])
            rest = "".join(lines[: span[0]] + lines[span[1] :])
            used = [a for a in re.findall(r"&(\w+)", old) if re.search(rf"\*{a}\b", rest)]
            if used:
                raise ConfigError(
                    f"{path}: the {algo} entry defines the anchor(s) {', '.join(used)} that other "
                    "entries use; move them to another entry by hand, then write the default"
                )
            lines[span[0] : span[1]] = block_lines
        text = "".join(lines)
    doc = yaml.safe_load(text)
    if doc["algos"][algo] != new:
        raise ConfigError(f"{path}: the written entry of {algo} does not read back as written")
    atomic_write_text(path, text)
    defaults._table.cache_clear()
    return path
