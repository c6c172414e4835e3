"""The Dockerfile without a Docker engine: what it copies exists (and is not .dockerignored),
it installs the runtime dependencies only, runs as non-root with a /healthz health check, and
starts the service with the README's command."""

from __future__ import annotations

import fnmatch
import json
import re
import shlex
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _instructions() -> list[tuple[str, str]]:
    text = (ROOT / "Dockerfile").read_text()
    text = re.sub(r"\\\n", " ", text)  # line continuations
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            word, _, rest = line.partition(" ")
            out.append((word.upper(), rest.strip()))
    return out


def _ignored(path: str) -> bool:
    patterns = [
        p.strip() for p in (ROOT / ".dockerignore").read_text().splitlines()
        if p.strip() and not p.startswith("#")
    ]  # fmt: skip
    parts = Path(path.rstrip("/")).parts
    prefixes = ["/".join(parts[: i + 1]) for i in range(len(parts))]
    return any(fnmatch.fnmatch(p, pat.lstrip("/")) for pat in patterns for p in prefixes)


def test_every_copied_path_exists_and_is_in_the_build_context() -> None:
    copies = [rest for word, rest in _instructions() if word == "COPY"]
    assert copies
    for rest in copies:
        args = [a for a in shlex.split(rest) if not a.startswith("--")]
        for src in args[:-1]:
            assert (ROOT / src).exists(), f"Dockerfile copies {src}, which does not exist"
            assert not _ignored(src), f"Dockerfile copies {src}, which .dockerignore excludes"


def test_the_image_installs_every_folder_of_the_package() -> None:
    from uniad.cli import _COMMAND_MODULES

    mapping = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    folders = mapping["package-dir"]
    copied = {shlex.split(rest)[0].rstrip("/") for w, rest in _instructions() if w == "COPY"}
    for package, folder in folders.items():
        assert folder in copied, f"the image lacks {folder}/, the folder of {package}"
    for module in ("uniad.cli", *_COMMAND_MODULES):
        package = max((p for p in folders if module.startswith(p)), key=len)
        assert folders[package] in copied, f"the image lacks the package of {module}"
    assert "models/uniad-nano" in copied  # the bundled model is baked in


def test_runtime_dependencies_only_and_python_version() -> None:
    ins = _instructions()
    base = [rest for w, rest in ins if w == "FROM"]
    assert len(base) == 1 and re.fullmatch(r"python:3\.\d+-slim", base[0])
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    wanted = re.search(r">=\s*3\.(\d+)", project["requires-python"]).group(1)
    assert int(base[0].split(":")[1].split("-")[0].split(".")[1]) >= int(wanted)
    runs = " ".join(rest for w, rest in ins if w == "RUN")
    pip = re.findall(r"pip install ([^&;]+)", runs)
    assert pip and all("[" not in p and "torch" not in p for p in pip), pip
    assert any(p.split()[-1] == "." for p in pip)
    assert "torch" not in " ".join(project["dependencies"])


def test_non_root_healthcheck_and_start_command_match_the_readme() -> None:
    ins = dict((w, rest) for w, rest in _instructions())  # last of each kind
    assert ins["USER"] not in ("root", "0")
    assert "/healthz" in ins["HEALTHCHECK"]
    cmd = json.loads(ins["CMD"])
    assert cmd == ["uniad", "serve"]
    makefile = (ROOT / "Makefile").read_text()
    run_target = re.search(r"^run:.*\n((?:\t.*\n)+)", makefile, re.M).group(1)
    assert run_target.strip().endswith("/bin/" + " ".join(cmd))
    readme = (ROOT / "README.md").read_text()
    assert "make run" in readme and "uniad serve" in readme
    assert "docker build -t uniad-service ." in readme
    ports = set(ins["EXPOSE"].split())
    for port in ports:
        assert f"-p {port}:{port}" in readme, f"README's docker run does not publish {port}"
    env = ins["ENV"]
    assert "UNIAD_MODELS=/app/models/uniad-nano" in env and "UNIAD_HOST=0.0.0.0" in env
