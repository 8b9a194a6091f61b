"""deploy/Dockerfile, deploy/requirements.lock and .dockerignore, checked without a container engine:
one slim Python 3.11 image for every service, pinned by digest, every dependency by version and
hash, built offline; every native library the wheels link is in the base image or installed by
the Dockerfile (ldd over the extension modules); the build context holds what the image copies and
nothing else; a non-root user, and signals that reach Python."""

from __future__ import annotations

import importlib.metadata as md
import importlib.util
import json
import re
import shutil
import subprocess
import sys
import tomllib
from functools import cache
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from tests.deploy.deploy_model import DEPLOY, REPO

DOCKERFILE = DEPLOY / "Dockerfile"
LOCK = DEPLOY / "requirements.lock"
DOCKERIGNORE = REPO / ".dockerignore"
BASE_PACKAGES = Path(__file__).with_name("data") / "python-3.11-slim-bookworm.packages"


def instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of the Dockerfile, continuation lines joined, comments dropped."""
    text = re.sub(r"\\\n", " ", DOCKERFILE.read_text())
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            word, _, rest = line.partition(" ")
            out.append((word.upper(), rest.strip()))
    return out


def of(word: str) -> list[str]:
    return [rest for w, rest in instructions() if w == word]


def load(name: str):
    spec = importlib.util.spec_from_file_location(name, DEPLOY / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def locked() -> dict[str, str]:
    build, run = load("make_lock").parse(LOCK.read_text())
    return {canonicalize_name(n): v for n, v in {**build, **run}.items()}


# --------------------------------------------------------------------------- base image, user, signals
def test_slim_python_311_base_pinned_by_digest():
    assert len(of("FROM")) == 1
    args = dict(a.split("=", 1) for a in of("ARG") if "=" in a)
    assert of("FROM")[0] == "${BASE_IMAGE}"
    assert re.fullmatch(r"python:3\.11-slim-bookworm@sha256:[0-9a-f]{64}", args["BASE_IMAGE"]), args


def test_runs_as_an_unprivileged_user():
    user = of("USER")[-1]
    uid = user.split(":")[0]
    assert uid not in ("root", "0")
    # the last USER comes after every RUN (nothing runs as root in the final image's processes)
    words = [w for w, _ in instructions()]
    assert max(i for i, w in enumerate(words) if w == "RUN") < max(i for i, w in enumerate(words) if w == "USER")


def test_signals_reach_python():
    assert of("STOPSIGNAL") == ["SIGTERM"]
    entry = json.loads(of("ENTRYPOINT")[-1])  # exec form: a JSON array, no shell in between
    assert entry[0].endswith("tini") and entry[-1] == "--"
    assert isinstance(json.loads(of("CMD")[-1]), list)


# --------------------------------------------------------------------------- reproducible install
def test_installs_the_hashed_lock_wheels_only_then_the_project_offline():
    runs = of("RUN")
    lock_run = next(r for r in runs if "-r requirements.lock" in r)
    for flag in ("--require-hashes", "--no-deps", "--only-binary=:all:"):
        assert flag in lock_run, flag
    project = next(r for r in runs if re.search(r"pip install .*\s\.(\s|$)", r))
    # no build isolation (it would fetch setuptools at build time) and no index at all
    for flag in ("--no-deps", "--no-build-isolation", "--no-index"):
        assert flag in project, flag
    assert runs.index(lock_run) < runs.index(project)
    assert all("pip check" in r for r in (lock_run, project))


def test_lock_has_one_hash_per_pin_and_the_build_backend():
    problems = load("make_lock").check(LOCK.read_text())
    assert problems == [], problems
    build_system = tomllib.loads((REPO / "pyproject.toml").read_text())["build-system"]
    assert build_system["build-backend"].startswith("setuptools")
    pins = locked()
    for req in map(Requirement, build_system["requires"]):
        assert req.specifier.contains(pins[canonicalize_name(req.name)]), req


def test_lock_pins_every_dependency_of_pyproject():
    pins = locked()
    for dep in tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]:
        req = Requirement(dep)
        name = canonicalize_name(req.name)
        assert name in pins, f"{req.name} is not in {LOCK.name}"
        assert req.specifier.contains(pins[name], prereleases=True), f"{req.name}=={pins[name]} violates {dep}"
    assert pins["eclipse-zenoh"] == "1.10.2"


def test_lock_is_the_closure_the_tests_ran_with():
    """Every package the run-time dependencies need is pinned, at the version installed here."""
    make_lock = load("make_lock")
    _build, run = make_lock.parse(LOCK.read_text())
    assert run == make_lock.runtime_closure(), (
        "deploy/requirements.lock is out of date: .venv/bin/python deploy/make_lock.py")


def test_dev_constraints_are_the_test_tools_the_tests_ran_with():
    make_lock = load("make_lock")
    assert make_lock.check_dev((DEPLOY / "dev-constraints.txt").read_text()) == [], (
        "deploy/dev-constraints.txt is out of date: .venv/bin/python deploy/make_lock.py")


def test_the_venv_was_installed_at_the_locked_versions():
    """scripts/setup.sh installs with the lock and the dev pins as constraints (no hashes, which
    would switch pip to --require-hashes), so a fresh venv (CI's) is the locked one whatever the
    index has published since."""
    written = Path(sys.prefix) / "constraints.txt"
    if not (Path(sys.prefix) / ".installed").exists():
        pytest.skip("this interpreter's environment was not made by scripts/setup.sh")
    lines = written.read_text().splitlines()
    assert not [ln for ln in lines if "--hash" in ln or ln.endswith("\\")]
    build, run = load("make_lock").parse(LOCK.read_text())
    dev = load("make_lock").dev_closure()
    pins = dict(ln.split("==", 1) for ln in lines)
    assert pins == {**build, **run, **{n: v for n, v in dev.items()}}
    for name, version in {**run, **dev}.items():
        assert md.version(name) == version, name


# --------------------------------------------------------------------------- build context
def _pattern_regex(pattern: str) -> re.Pattern:
    """A .dockerignore pattern (Go filepath.Match plus ``**``) as a regex over slash paths."""
    out, i = "", 0
    while i < len(pattern):
        if pattern.startswith("**/", i):
            out, i = out + "(?:.*/)?", i + 3
        elif pattern.startswith("**", i):
            out, i = out + ".*", i + 2
        elif pattern[i] == "*":
            out, i = out + "[^/]*", i + 1
        elif pattern[i] == "?":
            out, i = out + "[^/]", i + 1
        else:
            out, i = out + re.escape(pattern[i]), i + 1
    return re.compile(out)


def ignore_rules() -> list[tuple[bool, re.Pattern]]:
    rules = []
    for line in DOCKERIGNORE.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            negate = line.startswith("!")
            rules.append((negate, _pattern_regex(line.lstrip("!").strip("/"))))
    return rules


def in_context(rel: str) -> bool:
    """Whether the builder sends ``rel`` (a path relative to the repository root): the last matching
    rule decides; a rule matches a path or any of its parent directories (Docker's semantics)."""
    parts = rel.split("/")
    prefixes = ["/".join(parts[:i]) for i in range(1, len(parts) + 1)]
    excluded = False
    for negate, rx in ignore_rules():
        if any(rx.fullmatch(p) for p in prefixes):
            excluded = not negate
    return not excluded


def test_only_a_root_dockerignore_which_both_builders_read():
    """The legacy builder (and podman) read only <context>/.dockerignore; BuildKit prefers
    <Dockerfile>.dockerignore: there must be none, or the two would send different contexts."""
    assert DOCKERIGNORE.is_file()
    assert not (DEPLOY / "Dockerfile.dockerignore").exists()


def test_copies_only_what_exists_and_is_in_the_context():
    for args in of("COPY"):
        *sources, _dest = args.split()
        for src in sources:
            path = REPO / src
            assert path.exists(), src
            files = [path] if path.is_file() else [
                p for p in path.rglob("*") if p.is_file() and "__pycache__" not in p.parts]
            for f in files:
                assert in_context(f.relative_to(REPO).as_posix()), f"{f.relative_to(REPO)} is not sent to the builder"


def test_the_context_leaves_out_venvs_git_and_recordings():
    for rel in (".venv/bin/python", ".git/HEAD", "trials/x/session.mcap", "exo_ul8/__pycache__/x.pyc",
                "tests/deploy/test_image.py", "deploy/zenoh/dev-credentials.txt", "deploy/.env",
                "exo_ul8.egg-info/PKG-INFO", "bench/results/x.json"):
        assert not in_context(rel), rel


def test_every_package_of_pyproject_is_copied():
    find = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]
    tops = sorted({p.parent.name for p in REPO.glob("*/__init__.py")
                   if any(re.fullmatch(pat.replace("*", ".*"), p.parent.name) for pat in find["include"])})
    copied = {src for args in of("COPY") for src in args.split()[:-1]}
    assert tops and set(tops) <= copied, f"packages {sorted(set(tops) - copied)} are installed but not copied"


# --------------------------------------------------------------------------- native libraries
def apt_requests() -> list[str]:
    """The package arguments of every ``apt-get install`` of the Dockerfile, as written."""
    out: list[str] = []
    for run in of("RUN"):
        for m in re.finditer(r"apt-get install ([^&;|]*)", run):
            out += [w for w in m.group(1).split() if not w.startswith("-")]
    return out


def apt_pins() -> dict[str, str | None]:
    """package -> the exact version it is pinned to (``name=version``), None if unpinned."""
    return {name: (version or None) for name, _, version in (w.partition("=") for w in apt_requests())}


def apt_packages() -> set[str]:
    """The Debian packages the Dockerfile installs."""
    return set(apt_pins())


#: a Debian version: [epoch:]upstream[-revision], no range, no wildcard, no release name
DEBIAN_VERSION = re.compile(r"(\d+:)?[0-9][A-Za-z0-9.+~]*(-[A-Za-z0-9.+~]+)?")


def test_every_debian_package_is_pinned_to_an_exact_version():
    pins = apt_pins()
    assert {"tini", "libgomp1", "libquadmath0"} <= set(pins)
    unpinned = sorted(n for n, v in pins.items() if v is None)
    assert not unpinned, f"apt-get install without an exact version (name=version): {unpinned}"
    for name, version in pins.items():
        assert DEBIAN_VERSION.fullmatch(version or ""), f"{name}={version}: not an exact Debian version"
        assert "/" not in name and "*" not in (version or ""), name  # no target release, no glob
    assert not any(w.startswith(("-t", "--target-release")) for run in of("RUN") for w in run.split())


def _bookworm_host() -> bool:
    version = Path("/etc/debian_version")
    return shutil.which("apt-cache") is not None and version.exists() and version.read_text().startswith("12")


@pytest.mark.skipif(not _bookworm_host(), reason="needs a bookworm host with apt lists")
def test_the_pinned_versions_are_bookworms_where_this_host_can_tell():
    """On a bookworm host whose apt lists are present (apt-get update), each pin is a version the
    archive offers (the build would fail otherwise); a package the host's lists lack is skipped."""
    checked = 0
    for name, version in apt_pins().items():
        done = subprocess.run(["apt-cache", "madison", name], capture_output=True, text=True)
        offered = {line.split("|")[1].strip() for line in done.stdout.splitlines() if line.count("|") >= 2}
        if offered:
            assert version in offered, f"{name}={version} is not in this host's bookworm lists: {sorted(offered)}"
            checked += 1
    if not checked:
        pytest.skip("this host's apt lists are empty (apt-get update)")


@cache
def base_packages() -> frozenset[str]:
    return frozenset(line.strip() for line in BASE_PACKAGES.read_text().splitlines()
                     if line.strip() and not line.startswith("#"))


def extension_modules() -> list[Path]:
    """Every shared object the image's locked distributions install (as installed here)."""
    out = []
    for name in load("make_lock").runtime_closure():
        dist = md.distribution(name)
        out += [Path(dist.locate_file(f)) for f in dist.files or [] if re.search(r"\.so(\.\d+)*$", str(f))]
    return out


def debian_package(path: str) -> str | None:
    """The Debian package that owns a library path on this host (usr-merged paths tried both ways)."""
    real = str(Path(path).resolve())
    candidates = {path, real}
    for p in list(candidates):
        if p.startswith("/usr/lib/"):
            candidates.add(p.removeprefix("/usr"))
        elif p.startswith("/lib/"):
            candidates.add("/usr" + p)
    for p in sorted(candidates):
        done = subprocess.run(["dpkg-query", "-S", p], capture_output=True, text=True)
        if done.returncode == 0:
            return done.stdout.split(":", 1)[0].strip()
    return None


@pytest.mark.skipif(shutil.which("ldd") is None or shutil.which("dpkg-query") is None,
                    reason="needs ldd and dpkg (a Debian host like the image)")
def test_every_native_library_the_wheels_link_is_in_the_image():
    """ldd over every extension module of the locked wheels: each library found outside the wheels
    belongs to a package of the base image or of the Dockerfile's apt-get install (the image the
    libgomp1 crash came from had neither); a library ldd cannot find must be one the same wheel
    vendors (auditwheel's .libs directories load each other through the already-loaded copy)."""
    sos = extension_modules()
    assert len(sos) > 50, "the venv lacks the run-time wheels"
    site = {Path(p).resolve() for p in sys.path if p.endswith("site-packages")}
    vendored = {so.name for so in sos}
    needed: dict[str, set[str]] = {}
    missing = []
    for so in sos:
        done = subprocess.run(["ldd", str(so)], capture_output=True, text=True)
        for line in done.stdout.splitlines():
            m = re.match(r"\s*(\S+) => (.*?)\s*(\(0x[0-9a-f]+\))?$", line)
            if not m:
                continue
            soname, where = m.group(1), m.group(2)
            if where == "not found":
                if soname not in vendored:
                    missing.append(f"{so.name}: {soname}")
                continue
            resolved = Path(where).resolve()
            if any(s in resolved.parents for s in site):
                continue  # shipped inside a wheel
            needed.setdefault(where, set()).add(so.name)
    assert not missing, f"not found by ldd: {missing}"
    available = base_packages() | apt_packages()
    owners = {lib: debian_package(lib) for lib in needed}
    unowned = {lib: sorted(users)[:3] for lib, users in needed.items() if owners[lib] is None}
    assert not unowned, f"libraries of no Debian package: {unowned}"
    lacking = {lib: (owners[lib], sorted(needed[lib])[:3]) for lib in needed if owners[lib] not in available}
    assert not lacking, f"the image lacks these packages (add them to the Dockerfile's apt-get install): {lacking}"
    # the two the official slim image lacks: the reason they are in the Dockerfile
    assert {"libgomp1", "libquadmath0"} <= {owners[lib] for lib in needed} & apt_packages()


def test_the_build_check_imports_every_entry_point_and_module():
    """deploy/check_image.py (the Dockerfile runs it) loads every console script and imports every
    module; here, in the test environment, it passes."""
    runs = " ".join(of("RUN"))
    assert "python -I check_image.py exo-ul8" in runs
    done = subprocess.run([sys.executable, "-I", str(DEPLOY / "check_image.py"), "exo-ul8"], capture_output=True,
                          text=True, timeout=240, cwd=REPO)
    assert done.returncode == 0, done.stderr[-2000:]
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    for name in scripts:
        assert re.search(rf"^ok\s+{re.escape(name)}\s", done.stdout, re.M), name
