"""The ROS 2 package layout: package.xml, a real colcon build, and ros2-run resolution.

``ros2`` (ros2cli) is not installable from the pip wheels, so the executables are resolved
the way ``ros2 run`` resolves them: ``ament_index_python.get_package_prefix(package)`` under
the install's ``AMENT_PREFIX_PATH``, then ``<prefix>/lib/<package>/<executable>``, which
must be an executable file.
"""

from __future__ import annotations

import configparser
import functools
import importlib.util
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import pytest
from catkin_pkg.package import parse_package

import selfmon_ros

PACKAGE_NAME = "selfmon_ros"
EXPECTED_EXEC_DEPENDS = {
    "rclpy",
    "std_msgs",
    "sensor_msgs",
    "geometry_msgs",
    "visualization_msgs",
    "nav_msgs",
    "diagnostic_msgs",
    "std_srvs",
    "rcl_interfaces",
    "builtin_interfaces",
    "ament_index_python",
    "python3-numpy",
    "python3-scipy",
    "python3-networkx",
    "python3-yaml",
    "python3-tqdm",
    "python3-matplotlib",
    "python3-torch",
    "python3-rosbags",
}
EXPECTED_TEST_DEPENDS = {"python3-pytest"}
EXPECTED_EXECUTABLES = {"graph_sim", "loopback_env", "sim", "agent", "features", "evaluate"}
PYTHON_SITE_PACKAGES = Path("lib") / f"python{sys.version_info[0]}.{sys.version_info[1]}" / "site-packages"
BUILD_ARTEFACT_NAMES = {"build", "install", "log"}
COLCON_TIMEOUT_S = 300
EXECUTABLE_TIMEOUT_S = 60


# --------------------------------------------------------------------------- package.xml


def test_package_xml_is_format_3_ament_python_with_the_declared_dependencies(repo_root: Path) -> None:
    package = parse_package(str(repo_root))
    package.validate()  # names, version, maintainer e-mail, license

    assert package.name == PACKAGE_NAME
    assert package.package_format == 3
    assert package.version == selfmon_ros.__version__  # package.xml is the version's only home
    assert package.licenses == ["Apache-2.0"]
    assert [(m.name, m.email) for m in package.maintainers] == [
        ("selfmon_ros maintainers", "maintainer@selfmon-ros.org")
    ]
    assert [(e.tagname, e.content) for e in package.exports] == [("build_type", "ament_python")]
    assert {d.name for d in package.exec_depends} == EXPECTED_EXEC_DEPENDS
    assert {d.name for d in package.test_depends} == EXPECTED_TEST_DEPENDS
    assert package.build_depends == [] and package.buildtool_depends == []


def test_package_xml_references_the_format_3_schema(repo_root: Path) -> None:
    text = (repo_root / "package.xml").read_text()
    assert '<?xml-model href="http://download.ros.org/schema/package_format3.xsd"' in text


def test_setup_cfg_puts_scripts_where_ros2_run_looks(repo_root: Path) -> None:
    config = configparser.ConfigParser()
    config.read(repo_root / "setup.cfg")
    assert config["develop"]["script_dir"] == f"$base/lib/{PACKAGE_NAME}"
    assert config["install"]["install_scripts"] == f"$base/lib/{PACKAGE_NAME}"


# ------------------------------------------------------------------------------ colcon


class ColconBuild(NamedTuple):
    install_prefix: Path  # <install-base>/selfmon_ros (colcon's default isolated layout)
    output: str  # colcon's stdout and stderr


@pytest.fixture(scope="module")
def colcon_build(repo_root: Path, tmp_path_factory: pytest.TempPathFactory) -> ColconBuild:
    """Build this package alone with colcon into a temporary tree."""
    work = tmp_path_factory.mktemp("colcon")
    entries_before = {entry.name for entry in repo_root.iterdir()}
    environment = dict(os.environ, COLCON_HOME=str(work / "colcon_home"))  # no user defaults
    environment.pop("AMENT_PREFIX_PATH", None)
    command = [
        sys.executable, "-m", "colcon", "--log-base", str(work / "log"),
        "build",
        "--paths", str(repo_root),  # exactly this package: .venv holds other package.xml files
        "--build-base", str(work / "build"),
        "--install-base", str(work / "install"),
        "--executor", "sequential",
        "--event-handlers", "console_direct-",
    ]  # fmt: skip
    result = subprocess.run(
        command, cwd=work, env=environment, capture_output=True, text=True, timeout=COLCON_TIMEOUT_S
    )
    assert result.returncode == 0, f"colcon build failed:\n{result.stdout}\n{result.stderr}"

    new_entries = {entry.name for entry in repo_root.iterdir()} - entries_before
    junk = {name for name in new_entries if name in BUILD_ARTEFACT_NAMES or name.endswith(".egg-info")}
    assert junk == set(), f"colcon build left {junk} in the source tree"
    return ColconBuild(work / "install" / PACKAGE_NAME, result.stdout + result.stderr)


@pytest.fixture(scope="module")
def colcon_install(colcon_build: ColconBuild) -> Path:
    """Install prefix of the colcon build."""
    return colcon_build.install_prefix


@pytest.mark.ros
def test_colcon_build_raises_no_packaging_warnings(colcon_build: ColconBuild) -> None:
    # colcon-ros installs a missing ament index marker or manifest implicitly, but warns:
    # setup.py must install them itself so that a plain setuptools/pip install has them too.
    warnings = [line for line in colcon_build.output.splitlines() if "WARNING:colcon" in line]
    assert warnings == []


@pytest.mark.ros
def test_colcon_installs_the_ament_index_marker_and_package_xml(colcon_install: Path, repo_root: Path) -> None:
    marker = colcon_install / "share" / "ament_index" / "resource_index" / "packages" / PACKAGE_NAME
    assert marker.is_file()
    installed_manifest = colcon_install / "share" / PACKAGE_NAME / "package.xml"
    assert installed_manifest.read_bytes() == (repo_root / "package.xml").read_bytes()


@pytest.mark.ros
def test_colcon_installs_every_config_file(colcon_install: Path, repo_root: Path) -> None:
    sources = sorted(path for path in (repo_root / "config").iterdir() if path.is_file())
    assert sources, "config/ should ship at least the Fast DDS profile"
    for source in sources:
        installed = colcon_install / "share" / PACKAGE_NAME / "config" / source.name
        assert installed.read_bytes() == source.read_bytes(), source.name


def _ros2_run_executables(install_prefix: Path, monkeypatch: pytest.MonkeyPatch) -> dict[str, Path]:
    """Executables of the package as ``ros2 run`` finds them (ros2run.api logic)."""
    from ament_index_python.packages import get_package_prefix

    monkeypatch.setenv("AMENT_PREFIX_PATH", str(install_prefix))
    prefix = Path(get_package_prefix(PACKAGE_NAME))
    assert prefix == install_prefix
    executable_dir = prefix / "lib" / PACKAGE_NAME
    return {path.name: path for path in executable_dir.iterdir() if path.is_file() and os.access(path, os.X_OK)}


@pytest.mark.ros
def test_console_scripts_resolve_like_ros2_run(colcon_install: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    executables = _ros2_run_executables(colcon_install, monkeypatch)
    assert EXPECTED_EXECUTABLES <= set(executables), sorted(executables)


def _installed_environment(install_prefix: Path) -> dict[str, str]:
    """Environment that sees only the colcon install of this package (not the checkout)."""
    environment = dict(os.environ)
    environment["AMENT_PREFIX_PATH"] = str(install_prefix)
    environment["PYTHONPATH"] = str(install_prefix / PYTHON_SITE_PACKAGES)
    return environment


def _run_installed(
    install_prefix: Path, monkeypatch: pytest.MonkeyPatch, cwd: Path, name: str, *args: str
) -> subprocess.CompletedProcess[str]:
    """Run the installed executable ``name`` as ``ros2 run`` finds it, seeing only the install."""
    executable = _ros2_run_executables(install_prefix, monkeypatch)[name]
    environment = _installed_environment(install_prefix)
    return subprocess.run(
        [str(executable), *args], cwd=cwd, env=environment, capture_output=True, text=True, timeout=EXECUTABLE_TIMEOUT_S
    )


RunInstalled = Callable[..., subprocess.CompletedProcess[str]]


@pytest.fixture
def run_installed(colcon_install: Path, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> RunInstalled:
    """``run_installed(name, *args)``: :func:`_run_installed` on the colcon install, in ``tmp_path``."""
    return functools.partial(_run_installed, colcon_install, monkeypatch, tmp_path)


@pytest.mark.ros
def test_installed_loopback_env_runs_and_finds_the_installed_profile(
    run_installed: RunInstalled, colcon_install: Path
) -> None:
    help_result = run_installed("loopback_env", "--help")
    assert help_result.returncode == 0, help_result.stderr

    result = run_installed("loopback_env", "--domain-id", "23")
    assert result.returncode == 0, result.stderr
    installed_profile = colcon_install / "share" / PACKAGE_NAME / "config" / "fastdds_localhost.xml"
    assert f"export FASTRTPS_DEFAULT_PROFILES_FILE={installed_profile}" in result.stdout.splitlines()
    assert "export ROS_DOMAIN_ID=23" in result.stdout.splitlines()


@pytest.mark.ros
@pytest.mark.skipif(
    importlib.util.find_spec("graph_sim.cli") is None, reason="graph_sim.cli (the graph_sim entry point) not present"
)
def test_installed_graph_sim_help_runs(run_installed: RunInstalled) -> None:
    result = run_installed("graph_sim", "--help")
    assert result.returncode == 0, result.stderr


@pytest.mark.ros
def test_installed_evaluate_help_runs_and_the_checkpoint_is_installed(
    run_installed: RunInstalled, colcon_install: Path
) -> None:
    result = run_installed("evaluate", "--help")
    assert result.returncode == 0, result.stderr
    assert "--from-bag" in result.stdout
    shipped = colcon_install / PYTHON_SITE_PACKAGES / PACKAGE_NAME / "data" / "compact_synthetic.pt"
    assert shipped.is_file() and shipped.stat().st_size > 100_000
