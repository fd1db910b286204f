"""launch/*.launch.py (issue 14 part 1): a plain parse always, checking every node, executable,
launch argument, parameter and remapped topic against the package itself; and a load with
launch's Python API where it is importable (it is not on PyPI, so mostly skipped here).
"""
from __future__ import annotations

import ast
import importlib.util
import re

import pytest
import yaml

from fiducial_ins_ros.ros.estimator_node import NODE_NAME
from fiducial_ins_ros.ros.node_params import ALL_ESTIMATOR_NODE_PARAMS, SIM_PARAMS

from ros_test_helpers import REPO

LAUNCH = REPO / "launch"
FILES = ("estimator.launch.py", "demo.launch.py", "replay.launch.py")
PACKAGE = "fiducial_ins_ros"


def _console_scripts() -> set[str]:
    text = (REPO / "setup.py").read_text()
    return set(re.findall(r'"(\w+) = fiducial_ins_ros[\w.]*:main"', text))


def _call_name(node: ast.AST) -> str:
    f = node.func if isinstance(node, ast.Call) else None
    return f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else ""


def _calls(tree: ast.AST, name: str) -> list[ast.Call]:
    return [n for n in ast.walk(tree) if isinstance(n, ast.Call) and _call_name(n) == name]


def _kw(call: ast.Call, key: str) -> ast.AST | None:
    return next((k.value for k in call.keywords if k.arg == key), None)


def _str(node: ast.AST | None) -> str | None:
    return node.value if isinstance(node, ast.Constant) and isinstance(node.value, str) else None


class Parsed:
    """What one launch file declares and uses, read from its syntax tree."""

    def __init__(self, name: str) -> None:
        self.path = LAUNCH / name
        self.source = self.path.read_text()
        compile(self.source, str(self.path), "exec")              # valid Python
        self.tree = ast.parse(self.source)
        self.module_constants = {}
        for stmt in self.tree.body:
            if isinstance(stmt, ast.Assign) and isinstance(stmt.targets[0], ast.Name):
                try:
                    self.module_constants[stmt.targets[0].id] = ast.literal_eval(stmt.value)
                except ValueError:
                    pass
        self.declared = set()
        for c in _calls(self.tree, "DeclareLaunchArgument"):
            if c.args and _str(c.args[0]):
                self.declared.add(_str(c.args[0]))
            elif c.args and isinstance(c.args[0], ast.Name):       # a loop over a constant
                self.declared |= self._loop_names(c.args[0].id)
        self.used = {_str(c.args[0]) for c in _calls(self.tree, "LaunchConfiguration")
                     if c.args and _str(c.args[0])}
        for c in _calls(self.tree, "LaunchConfiguration"):
            if c.args and isinstance(c.args[0], ast.Name):
                self.used |= self._loop_names(c.args[0].id)
        self.nodes = _calls(self.tree, "Node")
        self.includes = _calls(self.tree, "IncludeLaunchDescription")

    def text(self, node: ast.AST | None) -> str | None:
        """A string constant, or a module constant's string value."""
        if isinstance(node, ast.Name):
            v = self.module_constants.get(node.id)
            return v if isinstance(v, str) else None
        return _str(node)

    def _loop_names(self, var: str) -> set[str]:
        """Names a comprehension variable ``var`` takes from a module constant."""
        out: set[str] = set()
        for comp in ast.walk(self.tree):
            if not isinstance(comp, (ast.ListComp, ast.GeneratorExp)):
                continue
            for gen in comp.generators:
                targets = [gen.target] if isinstance(gen.target, ast.Name) else \
                    list(getattr(gen.target, "elts", []))
                if not any(isinstance(t, ast.Name) and t.id == var for t in targets):
                    continue
                k = next(i for i, t in enumerate(targets)
                         if isinstance(t, ast.Name) and t.id == var)
                it = gen.iter
                if isinstance(it, ast.Call) and _call_name(it) == "zip":
                    it = it.args[k]
                    k = None
                if isinstance(it, ast.Name) and it.id in self.module_constants:
                    for item in self.module_constants[it.id]:
                        out.add(item if k is None or isinstance(item, str) else item[k])
        return out


@pytest.fixture(scope="module")
def parsed() -> dict[str, Parsed]:
    return {name: Parsed(name) for name in FILES}


def _subscribed_topics() -> set[str]:
    """The topics estimator_node subscribes, from its source (the DDS tests run them)."""
    src = (REPO / PACKAGE / "ros" / "estimator_node.py").read_text()
    return set(re.findall(r'(?:create_subscription|Subscription)\([^)]*?"(/[\w/]+)"', src, re.S))


def test_launch_files_exist_and_are_installed():
    for name in FILES:
        assert (LAUNCH / name).is_file(), name
    setup = (REPO / "setup.py").read_text()
    assert '("share/" + package_name + "/launch", glob("launch/*.launch.py"))' in setup
    assert 'glob("config/*.rviz")' in setup


def test_every_node_is_a_real_executable_with_real_parameters(parsed):
    scripts = _console_scripts()
    assert {"estimator_node", "sim_node"} <= scripts
    specs = {"estimator_node": {s.name for s in ALL_ESTIMATOR_NODE_PARAMS},
             "sim_node": {s.name for s in SIM_PARAMS}}
    seen = set()
    for p in parsed.values():
        for node in p.nodes:
            package, exe = p.text(_kw(node, "package")), p.text(_kw(node, "executable"))
            if package == "rviz2":
                assert exe == "rviz2"
                continue
            assert package == PACKAGE, (p.path.name, package)
            assert exe in scripts, (p.path.name, exe)
            seen.add((p.path.name, exe))
            if exe == "estimator_node":
                assert p.text(_kw(node, "name")) == NODE_NAME      # the params file's top key
            for d in ast.walk(_kw(node, "parameters") or ast.List(elts=[])):
                if isinstance(d, ast.Dict):
                    for k in d.keys:
                        key = _str(k)
                        assert key in specs[exe] | {"use_sim_time"}, (p.path.name, exe, key)
    assert seen == {("estimator.launch.py", "estimator_node"), ("demo.launch.py", "sim_node"),
                    ("replay.launch.py", "sim_node")}


def test_the_params_file_is_the_nodes(parsed):
    data = yaml.safe_load((REPO / "config" / "estimator.yaml").read_text())
    assert list(data) == [NODE_NAME]
    assert '"config",\n                                                "estimator.yaml"' in \
        parsed["estimator.launch.py"].source or '"config", "estimator.yaml"' in \
        parsed["estimator.launch.py"].source


def test_remappings_name_the_estimators_own_topics(parsed):
    est = parsed["estimator.launch.py"]
    topics = {t for _, t, _ in est.module_constants["TOPIC_ARGUMENTS"]}
    subscribed = _subscribed_topics()
    assert {"/imu/data", "/camera/image_raw", "/camera/camera_info"} <= subscribed
    assert topics == subscribed - {"~/set_pose"}, (topics, subscribed)
    (node,) = est.nodes
    remaps = _kw(node, "remappings")
    assert isinstance(remaps, ast.ListComp) and "TOPIC_ARGUMENTS" in ast.unparse(remaps)
    # replay passes the same topic arguments on, with the same defaults
    rep = parsed["replay.launch.py"]
    assert tuple(rep.module_constants["TOPIC_ARGUMENTS"]) == tuple(
        name for name, _, _ in est.module_constants["TOPIC_ARGUMENTS"])
    assert tuple(rep.module_constants["ESTIMATOR_TOPICS"]) == tuple(
        t for _, t, _ in est.module_constants["TOPIC_ARGUMENTS"])


def test_every_launch_configuration_is_declared_and_includes_pass_known_arguments(parsed):
    for p in parsed.values():
        assert p.used <= p.declared, (p.path.name, p.used - p.declared)
    est_args = parsed["estimator.launch.py"].declared
    assert {"params_file", "use_sim_time", "imu_topic", "image_topic",
            "camera_info_topic"} <= est_args
    for name in ("demo.launch.py", "replay.launch.py"):
        (inc,) = parsed[name].includes
        assert "estimator.launch.py" in ast.unparse(inc.args[0])
        passed = set(re.findall(r"\('(\w+)'", ast.unparse(_kw(inc, "launch_arguments")))) | \
            set(re.findall(r"'(\w+)': ", ast.unparse(_kw(inc, "launch_arguments"))))
        passed |= parsed[name]._loop_names("name") & est_args
        assert "use_sim_time" in passed and passed <= est_args, (name, passed - est_args)
    assert "bag" in parsed["replay.launch.py"].declared


def test_rviz_config_the_demo_opens_is_installed(parsed):
    assert '"fiducial_ins.rviz"' in parsed["demo.launch.py"].source
    assert (REPO / "config" / "fiducial_ins.rviz").is_file()


def test_launch_files_load_with_the_launch_api():
    launch = pytest.importorskip("launch")
    pytest.importorskip("launch_ros")
    from launch.actions import DeclareLaunchArgument, IncludeLaunchDescription
    from launch_ros.actions import Node

    for name in FILES:
        spec = importlib.util.spec_from_file_location(name.replace(".", "_"), LAUNCH / name)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        ld = mod.generate_launch_description()
        assert isinstance(ld, launch.LaunchDescription)
        args = {e.name for e in ld.entities if isinstance(e, DeclareLaunchArgument)}
        assert args == Parsed(name).declared, name
        assert any(isinstance(e, (Node, IncludeLaunchDescription)) for e in ld.entities)
