"""Typed configuration: YAML round trip, strict keys and types, dotted names."""
import pytest

from kinect_slam.config import Config, load_config, save_config
from kinect_slam.errors import ConfigError


def test_defaults_round_trip(tmp_path):
    config = Config()
    config.set('features.type', 'sift')
    config.set('ransac.seed', 4)
    save_config(config, tmp_path / 'c.yaml')
    loaded = load_config(tmp_path / 'c.yaml')
    assert loaded == config
    assert loaded.features.type == 'sift' and loaded.ransac.seed == 4


def test_unknown_key_is_named(tmp_path):
    path = tmp_path / 'bad.yaml'
    path.write_text('ransac:\n  seed: 1\n  iterationz: 5\n')
    with pytest.raises(ConfigError, match=r"bad.yaml:3: unknown config key 'ransac.iterationz'"):
        load_config(path)
    path.write_text('ransack:\n  seed: 1\n')
    with pytest.raises(ConfigError, match=r"'ransack.seed'"):
        load_config(path)


@pytest.mark.parametrize('key, value', [('ransac.seed', 'three'), ('ransac.seed', 1.5),
                                        ('gicp.enabled', 'yes'), ('features.type', 'akaze'),
                                        ('ransac.inlier_threshold_m', True)])
def test_wrong_types_and_choices(key, value):
    with pytest.raises(ConfigError, match=key.split('.')[1]):
        Config().set(key, value)


def test_flat_names_cover_every_key():
    flat = Config().flat()
    assert flat['features.type'] == 'orb'
    config = Config()
    for name, value in flat.items():
        config.set(name, value)  # every dotted name is settable with its own default
    assert config == Config()


def test_bad_yaml_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match='cannot read'):
        load_config(tmp_path / 'missing.yaml')
    (tmp_path / 'x.yaml').write_text('features: [1, 2')
    with pytest.raises(ConfigError, match='not valid YAML'):
        load_config(tmp_path / 'x.yaml')
    (tmp_path / 'y.yaml').write_text('- 1\n')
    with pytest.raises(ConfigError, match='mapping'):
        load_config(tmp_path / 'y.yaml')


def test_a_yaml_alias_bomb_or_a_fifo_is_one_line_at_once(tmp_path):
    """800 bytes of nested aliases ('billion laughs': 9 levels of 9) took minutes and 4.8 GB
    naming every key for the messages; a FIFO as the file was read for ever."""
    import os

    import yaml

    from kinect_slam.config import _key_lines

    def bomb(levels: int) -> str:
        rows = ['x0: &x0 {' + ', '.join(f'k{i}: 1' for i in range(9)) + '}']
        rows += [f'x{n}: &x{n} {{' + ', '.join(f'k{i}: *x{n - 1}' for i in range(9)) + '}'
                 for n in range(1, levels)]
        return '\n'.join(rows) + '\n'
    # 5 levels named 672 603 keys before (0.6 s); each mapping is named once now
    assert len(_key_lines(yaml.compose(bomb(5), Loader=yaml.SafeLoader))) == 5 + 5 * 9
    (tmp_path / 'laughs.yaml').write_text(bomb(9))
    with pytest.raises(ConfigError, match=r"laughs.yaml:1: unknown config key 'x0.k0'"):
        load_config(tmp_path / 'laughs.yaml')
    os.mkfifo(tmp_path / 'fifo.yaml')
    with pytest.raises(ConfigError, match=r'fifo.yaml: not a regular file'):
        load_config(tmp_path / 'fifo.yaml')


@pytest.mark.parametrize('key, value', [('features.max_features', 100_001),
                                        ('features.orb_levels', 33)])
def test_values_opencv_cannot_allocate_are_refused(key, value):
    """2147483647 features or pyramid levels passed the rules and ended in OpenCV's
    std::bad_alloc (a run of 0 frames, `error: error: std::bad_alloc`)."""
    with pytest.raises(ConfigError, match=key.split('.')[1]):
        Config().set(key, value)


def test_numbers_with_an_exponent_are_numbers(tmp_path):
    """YAML 1.1 (PyYAML) reads 1e-3 as text: 'must be a number, got '1e-3''. Files and --set
    read YAML 1.2's floats; a quoted one stays text."""
    config = Config().apply_overrides(['gicp.max_correction_m=4e-2', 'octree.resolution=2E-2'])
    assert (config.gicp.max_correction_m, config.octree.resolution) == (0.04, 0.02)
    (tmp_path / 'c.yaml').write_text('octree:\n  resolution: 3e-2\n')
    assert load_config(tmp_path / 'c.yaml').octree.resolution == 0.03
    with pytest.raises(ConfigError, match="must be a number, got '3e-2'"):
        Config().apply_overrides(['octree.resolution="3e-2"'])


def test_a_key_twice_in_one_mapping_is_refused(tmp_path):
    """PyYAML keeps the last of two equal keys: a config's first value, or a batch SPEC's
    first configuration of one name, vanished without a word."""
    (tmp_path / 'c.yaml').write_text('octree:\n  resolution: 0.1\n  resolution: 0.2\n')
    with pytest.raises(ConfigError, match=r"c.yaml:3:3: not valid YAML \(the key 'resolution' "
                                          r"twice in one mapping\)"):
        load_config(tmp_path / 'c.yaml')


def test_renamed_sections_are_refused_with_their_new_name(tmp_path):
    (tmp_path / 'old.yaml').write_text('relocalisation:\n  min_inliers: 20\n')
    with pytest.raises(ConfigError, match="section 'relocalisation' is now 'relocalization'"):
        load_config(tmp_path / 'old.yaml')
    config = load_config(None).apply_overrides(['relocalization.min_inlier_ratio=0.4',
                                                'localization.top_k=5'])
    assert config.relocalization.min_inlier_ratio == 0.4 and config.localization.top_k == 5
    with pytest.raises(ConfigError, match='expected SECTION.KEY=VALUE'):
        config.apply_overrides(['localization.top_k'])


def test_a_map_of_the_old_format_is_refused_in_one_line(tmp_path):
    import json

    from kinect_slam.errors import DataError
    from kinect_slam.slam import Slam
    (tmp_path / 'map.json').write_text(json.dumps({'format': 'kinect_slam.map', 'version': 1}))
    with pytest.raises(DataError, match='version 1 is not supported .*reads versions 2, 3'):
        Slam.load(tmp_path)


def test_numpy_numbers_are_values_and_misspelt_attributes_are_refused(tmp_path):
    """A sweep's np.int64(500) was refused as `must be an integer, got np.int64(500)`; a key
    assigned as an attribute with a typo (`c.features.max_featurs = 10`) ran with the
    default; a YAML section of no keys (`bogus: {}`) was taken."""
    import numpy as np
    import yaml
    config = Config()
    config.set('features.max_features', np.int64(500))
    config.set('octree.resolution', np.float32(0.05))
    config.set('mapping.mesh', np.bool_(True))
    assert (config.features.max_features, config.octree.resolution, config.mapping.mesh) == \
        (500, 0.05, True)
    assert type(config.features.max_features) is int
    config.gicp.max_iterations = np.int32(20)  # as an attribute: of the key's type after
    config.validate()
    assert type(config.gicp.max_iterations) is int
    yaml.safe_dump(config.to_dict())  # numpy scalars would not dump
    with pytest.raises(ConfigError, match='must be an integer, got 2.5'):
        Config().set('features.max_features', np.float64(2.5))
    misspelt = Config()
    misspelt.features.max_featurs = 10
    with pytest.raises(ConfigError, match=r"unknown config key 'features.max_featurs' "
                                          r"\(assigned as an attribute\)"):
        misspelt.validate()
    section = Config()
    section.featurs = 3
    with pytest.raises(ConfigError, match="unknown config section 'featurs'"):
        section.validate()
    (tmp_path / 'c.yaml').write_text('features:\nbogus: {}\n')
    with pytest.raises(ConfigError, match=r"c.yaml:2: unknown config key 'bogus' \(a section"):
        load_config(tmp_path / 'c.yaml')
    (tmp_path / 'c.yaml').write_text('features:\n# max_features: 10\n')
    assert load_config(tmp_path / 'c.yaml').features.max_features == Config().features.max_features
