"""ROS parameters <-> the library's Config, and the nodes' own parameters.

Every config key is a parameter with the same dotted name (`gicp.max_iterations`). The
`config_file` parameter names a YAML file in the library's format (the CLI's `--config`); its
values become the parameters' defaults, so `-p key:=value` and `--params-file` override it and
`ros2 param get` shows the value in force. Config parameters are read at start-up only.

Problems (wrong type, unknown key, an override of a config key that does not exist) raise
ConfigError naming the parameter: the node's main() turns that into one line and exit code 1.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Iterable

from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.node import Node

from kinect_slam.config import Config, coerce_value, load_config, read_yaml
from kinect_slam.errors import ConfigError, first_line

CONFIG_FILE = 'config_file'


def declare_config(node: Node, sections: Iterable[str] | None = None,
                   defaults: dict[str, tuple[Any, str]] | None = None) -> Config:
    """Declare `config_file` and every config key (or those of `sections`) on `node`; the Config.

    The keys are dynamically typed so that `-p gicp.max_correspondence_m:=1` (an integer on the
    command line) is accepted for a float key; Config.set checks every value.
    defaults: {key: (value, why)}, the node's own default of a key where it differs from the
    library's; the config file and parameter overrides still win, `why` joins the description.
    """
    path = node.declare_parameter(
        CONFIG_FILE, '', ParameterDescriptor(
            description='YAML configuration file (the format of `kinect-slam run --config`); '
                        'its values are the defaults of the config parameters',
            read_only=True)).value
    if not isinstance(path, str):
        raise ConfigError(f'parameter {CONFIG_FILE} must be a path (string), got {path!r}')
    config = load_config(path or None)
    defaults = defaults or {}
    in_file = _keys_in_file(path) if path and defaults else set()
    for name, (value, _) in defaults.items():
        if name not in in_file:
            config.set(name, value)
    wanted = None if sections is None else set(sections)
    names = []
    for name, default in config.flat().items():
        if wanted is not None and name.partition('.')[0] not in wanted:
            continue
        description = f'kinect_slam config key {name} (read at start-up)'
        if name in defaults:
            description += f'; {defaults[name][1]}'
        descriptor = ParameterDescriptor(description=description, dynamic_typing=True)
        value = node.declare_parameter(name, default, descriptor).value
        if default is None and value == 'null':
            value = _unset(node, name, descriptor)
        config.set(name, value)
        names.append(name)
    config.validate()  # the rules between keys, once all are set
    _freeze(node, names)
    return config


def _unset(node: Node, name: str, descriptor: ParameterDescriptor) -> None:
    """`ros2 param dump` writes an unset parameter (a config value of None, e.g.
    data.depth_scale) as `null`, and rcl's YAML parser hands that back as the text 'null' when
    the dump is given as --params-file: declare the parameter unset again, so that the next
    dump is the same."""
    node.undeclare_parameter(name)
    node.declare_parameter(name, None, descriptor, ignore_override=True)
    return None


def _keys_in_file(path: str) -> set[str]:
    """Dotted keys a config file sets (load_config has already checked it)."""
    _, lines = read_yaml(Path(path), ConfigError, 'config', with_lines=True)
    return {name for name in lines if name.count('.') == 1}


def reject_unknown_overrides(node: Node) -> None:
    """Call after declaring every parameter: an override of an undeclared dotted name
    (`gicp.max_iteration:=5`, `bogus.key:=1`: config keys are the dotted names) is an error;
    undotted names a node does not use (perhaps meant for another node of a shared params
    file) are warned about; rclpy's `qos_overrides.` are left to rclpy."""
    keys = Config().flat()
    sections = sorted({key.partition('.')[0] for key in keys})
    # rclpy keeps the overrides given to this node (command line, params files) here; there is
    # no public accessor.
    overrides = getattr(node, '_parameter_overrides', {})
    for name in sorted(overrides):
        if node.has_parameter(name) or name.startswith('qos_overrides.'):
            continue
        section = name.partition('.')[0]
        if section in sections:
            raise ConfigError(f'unknown parameter {name!r}: config section {section!r} has no '
                              f'such key')
        if '.' in name:
            raise ConfigError(f'unknown parameter {name!r}: no config section {section!r} '
                              f'(sections: {", ".join(sections)})')
        node.get_logger().warning(f'parameter {name!r} is not used by this node')


def _freeze(node: Node, names: list[str]) -> None:
    """Reject run-time changes of config parameters: the pipeline is built from them once."""
    frozen = set(names)

    def check(parameters) -> SetParametersResult:
        for parameter in parameters:
            if parameter.name in frozen:
                return SetParametersResult(
                    successful=False,
                    reason=f'{parameter.name} is read at start-up; restart the node to change it')
        return SetParametersResult(successful=True)

    node.add_on_set_parameters_callback(check)


def node_parameter(node: Node, name: str, default: Any, description: str) -> Any:
    """Declare one of the node's own parameters and return its value, of default's type.

    A float parameter accepts an integer override; a list parameter takes a list of numbers or
    strings like its default. ConfigError names the parameter when the type is wrong. The value
    is read once, at start-up: the parameter is read-only, so `ros2 param set` is refused
    rather than accepted and ignored.
    """
    value = node.declare_parameter(name, default, ParameterDescriptor(
        description=description, dynamic_typing=True, read_only=True)).value
    return coerce(name, value, default)


def coerce(name: str, value: Any, default: Any) -> Any:
    """value checked against the type of default (lists: of numbers); numbers must be
    finite."""
    kind = type(default)
    if kind in (list, tuple):
        if isinstance(value, (list, tuple)) or hasattr(value, 'tolist'):
            values = list(value)
            if all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                   for v in values):
                return [float(v) for v in values]
        raise ConfigError(f'parameter {name} must be a list of finite numbers, got {value!r}')
    value = coerce_value(f'parameter {name}', value, kind)
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f'parameter {name} must be a finite number, got {value!r}')
    return value


def positive(name: str, value: float, allow_zero: bool = False) -> float:
    if value < 0 or (value == 0 and not allow_zero):
        wanted = 'non-negative' if allow_zero else 'positive'
        raise ConfigError(f'parameter {name} must be {wanted}, got {value}')
    return value


def choice(name: str, value: str, choices: Iterable[str]) -> str:
    choices = tuple(choices)
    if value not in choices:
        raise ConfigError(f'parameter {name} must be one of {", ".join(choices)}, got {value!r}')
    return value


def topic_error(name: str, topic: str, error: Exception) -> ConfigError:
    """One line naming topic parameter `name` for rclpy's or rcl's refusal of its value (a
    NameValidationException, or the RCLError of resolving it: `..., at /project/src/...`)."""
    reason = first_line(error).split(', at /')[0].rstrip(':')
    return ConfigError(f'parameter {name}: {topic!r}: {reason}')


def transport_topic(node: Node, topic: str, suffix: str) -> str:
    """The topic of an image_transport transport (`suffix`: '/compressed', '/compressedDepth';
    '' for raw) of base topic `topic`: the subtopic of the base as the node's remaps resolve
    it, as image_transport makes it (`-r camera/rgb/image_color:=/foo` gives /foo/compressed).
    rcl's RCLError (a RuntimeError) when `topic` is no valid name."""
    return node.resolve_topic_name(topic) + suffix if suffix else topic
