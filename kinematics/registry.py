"""Read-only view of a model registry folder (docs/model-artifact.md, "Registry").

One sub-folder per version, named by its version, and `aliases.json` mapping names such as
"champion" to versions. A version counts once its folder holds a card whose version is the
folder's name, so a version still being written under a temporary name is not seen.
"""

from __future__ import annotations

import os
from pathlib import Path

from cablesquad.errors import UserError
from cablesquad.jsonfile import from_json
from kinematics.artifact import CARD, ArtifactError, read_card

ALIASES = "aliases.json"


class UnknownVersion(UserError):
    """A name that is no version, alias or unique prefix of a version in the registry."""


class ModelRegistry:
    """Lists the versions of a registry and resolves a version, a unique prefix or an alias."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    def versions(self) -> list[dict]:
        """The cards of every complete version, oldest first (by `created`, then version)."""
        cards = []
        folders = sorted(p for p in self.root.iterdir() if p.is_dir()) if self.root.is_dir() else []
        for folder in folders:
            try:
                card = from_json((folder / CARD).read_text(encoding="utf-8"))
            except (OSError, ValueError, RecursionError):
                continue
            if isinstance(card, dict) and card.get("version") == folder.name:
                cards.append(card)
        return sorted(cards, key=lambda c: (str(c.get("created", "")), c["version"]))

    def aliases(self) -> dict[str, str]:
        """Alias -> version, from aliases.json ({} when there is none)."""
        path = self.root / ALIASES
        try:
            aliases = from_json(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            if path.is_symlink():
                raise ArtifactError(f"{path}: a link to {os.readlink(path)}, which does not exist") from None
            return {}
        except (OSError, ValueError, RecursionError) as exc:
            raise ArtifactError(f"{path}: cannot be read as JSON ({exc})") from None
        if not (isinstance(aliases, dict) and all(isinstance(k, str) and isinstance(v, str) for k, v in aliases.items())):
            raise ArtifactError(f"{path}: expected a JSON object of alias -> version strings")
        return aliases

    def resolve(self, name: str) -> Path:
        """The folder of a version given in full, as an alias, or as a unique prefix."""
        versions = [card["version"] for card in self.versions()]
        aliases = self.aliases()
        if name in versions:
            return self.root / name
        if name in aliases:
            if aliases[name] not in versions:
                self._refuse_unreadable(aliases[name])
                raise UnknownVersion(
                    f"{self.root / ALIASES}: alias {name!r} points to version {aliases[name]!r}, "
                    f"which is not in the registry ({_listing(versions, {})})"
                )
            return self.root / aliases[name]
        matches = [v for v in versions if name and v.startswith(name)]
        if len(matches) == 1:
            return self.root / matches[0]
        if matches:
            raise UnknownVersion(f"{self.root}: {name!r} is a prefix of several versions: {', '.join(matches)}")
        self._refuse_unreadable(name)
        raise UnknownVersion(f"{self.root}: no version or alias {name!r} ({_listing(versions, aliases)})")

    def _refuse_unreadable(self, name: str) -> None:
        """Raise what is wrong with the card of version folder `name` when there is one (a damaged card is no version)."""
        folder = self.root / name
        in_registry = self.root.is_dir() and name in {p.name for p in self.root.iterdir() if p.is_dir()}
        if in_registry and ((folder / CARD).exists() or (folder / CARD).is_symlink()):
            card = read_card(folder)
            raise ArtifactError(f"{folder / CARD}: version {card.get('version')!r} is not its folder's name {name!r}")


def _listing(versions: list[str], aliases: dict[str, str]) -> str:
    if not versions:
        return "the registry has no versions"
    known = f"versions: {', '.join(versions)}"
    return known + (f"; aliases: {', '.join(f'{k} -> {v}' for k, v in sorted(aliases.items()))}" if aliases else "")
