"""tools/install.sh installs every extra pyproject.toml declares (the README's commands use them all)."""

from __future__ import annotations

import re
import sys

from px4mock import REPO

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


def _installed_extras() -> set[str]:
    text = (REPO / "tools" / "install.sh").read_text()
    found = re.findall(r'install[^\n]*-e\s+"\.\[([^\]]*)\]"', text)
    assert len(found) == 1, found
    return {x.strip() for x in found[0].split(",")}


def test_install_sh_installs_every_declared_extra():
    declared = set(tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"])
    assert _installed_extras() == declared


def test_readme_names_the_extras_install_sh_installs():
    readme = (REPO / "README.md").read_text()
    m = re.search(r"installs the package with its `\[([^\]]*)\]` extras", readme)
    assert m, "README no longer says which extras tools/install.sh installs"
    assert {x.strip() for x in m.group(1).split(",")} == _installed_extras()
