"""The installed LIBERO's four suites equal the original LIBERO's.

The reference below was computed from ``hf-libero`` 0.1.4 (LeRobot's copy of the original
LIBERO bddl files and ``.pruned_init`` files; ``pip download --no-deps hf-libero``): per
task, in LIBERO's default order, the task name, its instruction (LIBERO's
``grab_language_from_filename``), the first 16 hex digits of the sha256 of the bddl file's
bytes, the state width, and the sha256 of the 50 initial states as C-ordered float64 bytes.
docs/libero.md says how to recompute it.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import pytest

from team_vla.eval.libero_env import list_tasks, load_init_states
from team_vla.eval.protocol import NUM_INIT_STATES, SUITES

pytestmark = pytest.mark.libero

REFERENCE: dict[str, list[tuple[str, str, str, int, str]]] = {
    'libero_spatial': [
        ('pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate', 'pick up the black bowl between the plate and the ramekin and place it on the plate', '9b59eb1287802868', 92, 'f061b67788d54100'),
        ('pick_up_the_black_bowl_next_to_the_ramekin_and_place_it_on_the_plate', 'pick up the black bowl next to the ramekin and place it on the plate', '53a7516571412a2f', 92, '741e6a01d8a438dd'),
        ('pick_up_the_black_bowl_from_table_center_and_place_it_on_the_plate', 'pick up the black bowl from table center and place it on the plate', '5e19880ebc844f86', 92, '1b33afd2ef56f08e'),
        ('pick_up_the_black_bowl_on_the_cookie_box_and_place_it_on_the_plate', 'pick up the black bowl on the cookie box and place it on the plate', '3d4ccf070c3d9883', 92, '29ad3b281adf036e'),
        ('pick_up_the_black_bowl_in_the_top_drawer_of_the_wooden_cabinet_and_place_it_on_the_plate', 'pick up the black bowl in the top drawer of the wooden cabinet and place it on the plate', '4371189e11d9fd29', 92, '74fce7c2cb14c136'),
        ('pick_up_the_black_bowl_on_the_ramekin_and_place_it_on_the_plate', 'pick up the black bowl on the ramekin and place it on the plate', '10239815a9d18ad5', 92, 'd611acc856ca2743'),
        ('pick_up_the_black_bowl_next_to_the_cookie_box_and_place_it_on_the_plate', 'pick up the black bowl next to the cookie box and place it on the plate', '566c65596f3472e7', 92, '9a09c478316b1287'),
        ('pick_up_the_black_bowl_on_the_stove_and_place_it_on_the_plate', 'pick up the black bowl on the stove and place it on the plate', 'dd11837141a30d87', 92, '25f89cad10aa0eb6'),
        ('pick_up_the_black_bowl_next_to_the_plate_and_place_it_on_the_plate', 'pick up the black bowl next to the plate and place it on the plate', 'c8fbb9effa27b947', 92, 'b8ff27041833d0b8'),
        ('pick_up_the_black_bowl_on_the_wooden_cabinet_and_place_it_on_the_plate', 'pick up the black bowl on the wooden cabinet and place it on the plate', '5293e759381b477e', 92, '3d5ba6f930982921'),
    ],
    'libero_object': [
        ('pick_up_the_alphabet_soup_and_place_it_in_the_basket', 'pick up the alphabet soup and place it in the basket', 'df088984da13131f', 110, 'ca535ced3650d201'),
        ('pick_up_the_cream_cheese_and_place_it_in_the_basket', 'pick up the cream cheese and place it in the basket', '7019f37ee158d67a', 110, '417d227174af473a'),
        ('pick_up_the_salad_dressing_and_place_it_in_the_basket', 'pick up the salad dressing and place it in the basket', '024978e9e8f43a49', 110, '2f5a7166ed3bd4ac'),
        ('pick_up_the_bbq_sauce_and_place_it_in_the_basket', 'pick up the bbq sauce and place it in the basket', '8a7e37b76fce5621', 110, '8c03708c5212d2bf'),
        ('pick_up_the_ketchup_and_place_it_in_the_basket', 'pick up the ketchup and place it in the basket', '4a4e545483a3fe30', 110, '6faad28d89216b0c'),
        ('pick_up_the_tomato_sauce_and_place_it_in_the_basket', 'pick up the tomato sauce and place it in the basket', 'b1f4bb69d256a05f', 110, '914d1fc18e4cebe4'),
        ('pick_up_the_butter_and_place_it_in_the_basket', 'pick up the butter and place it in the basket', '5d8053b40ff33246', 110, 'eb823f57a98a2189'),
        ('pick_up_the_milk_and_place_it_in_the_basket', 'pick up the milk and place it in the basket', '9910aabf6717e8ba', 110, '82583c0d32fe9f1b'),
        ('pick_up_the_chocolate_pudding_and_place_it_in_the_basket', 'pick up the chocolate pudding and place it in the basket', '674ceabc400b7b16', 110, 'bc691a27f4a0df63'),
        ('pick_up_the_orange_juice_and_place_it_in_the_basket', 'pick up the orange juice and place it in the basket', '6298533e7bcfb83e', 110, 'a60c6b941e3289cc'),
    ],
    'libero_goal': [
        ('open_the_middle_drawer_of_the_cabinet', 'open the middle drawer of the cabinet', '832ab48ec476807c', 79, '1133a02c725c13f8'),
        ('put_the_bowl_on_the_stove', 'put the bowl on the stove', 'c6812d6c988be830', 79, 'd41fd0d4a44d4145'),
        ('put_the_wine_bottle_on_top_of_the_cabinet', 'put the wine bottle on top of the cabinet', '2ef6f403a8451e21', 79, 'cf36284929e175df'),
        ('open_the_top_drawer_and_put_the_bowl_inside', 'open the top drawer and put the bowl inside', '3056e4dc72ee5904', 79, 'df3b940e6b49778a'),
        ('put_the_bowl_on_top_of_the_cabinet', 'put the bowl on top of the cabinet', '2ffba859a154f50c', 79, '3fbc901878061de9'),
        ('push_the_plate_to_the_front_of_the_stove', 'push the plate to the front of the stove', '26f22f8ad39a4b2b', 79, '6d698a58b164ec2c'),
        ('put_the_cream_cheese_in_the_bowl', 'put the cream cheese in the bowl', '81c54eace32b9246', 79, '3fc023d474f38f67'),
        ('turn_on_the_stove', 'turn on the stove', 'cbd2a0514d53226c', 79, 'ca5b1592af2b579a'),
        ('put_the_bowl_on_the_plate', 'put the bowl on the plate', '358b7781437e412c', 79, 'a98d552fc52e737b'),
        ('put_the_wine_bottle_on_the_rack', 'put the wine bottle on the rack', '3d3ee18139056aa3', 79, '64179af525adbea6'),
    ],
    'libero_10': [
        ('LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket', 'put both the alphabet soup and the tomato sauce in the basket', '2e661058917f683a', 123, '0a3fec5f02eebb70'),
        ('LIVING_ROOM_SCENE2_put_both_the_cream_cheese_box_and_the_butter_in_the_basket', 'put both the cream cheese box and the butter in the basket', '3f552805c7ab34c4', 123, 'b1052d497a7e006f'),
        ('KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it', 'turn on the stove and put the moka pot on it', '491835cc2eb6956f', 47, '9631343c40bbe5de'),
        ('KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet_and_close_it', 'put the black bowl in the bottom drawer of the cabinet and close it', '5255fe54d7f25fad', 51, '9b5e7c410fc67376'),
        ('LIVING_ROOM_SCENE5_put_the_white_mug_on_the_left_plate_and_put_the_yellow_and_white_mug_on_the_right_plate', 'put the white mug on the left plate and put the yellow and white mug on the right plate', '0c6749b920bff1e1', 84, 'a7356fbcba37b1fd'),
        ('STUDY_SCENE1_pick_up_the_book_and_place_it_in_the_back_compartment_of_the_caddy', 'pick up the book and place it in the back compartment of the caddy', '07ca32c940d70c06', 45, 'adc7c3fd13bfd80e'),
        ('LIVING_ROOM_SCENE6_put_the_white_mug_on_the_plate_and_put_the_chocolate_pudding_to_the_right_of_the_plate', 'put the white mug on the plate and put the chocolate pudding to the right of the plate', 'dbc9464b424cdc9b', 71, '646804b35c86e619'),
        ('LIVING_ROOM_SCENE1_put_both_the_alphabet_soup_and_the_cream_cheese_box_in_the_basket', 'put both the alphabet soup and the cream cheese box in the basket', 'e27ab37f512fe42e', 84, 'fec6c3312d8d73c4'),
        ('KITCHEN_SCENE8_put_both_moka_pots_on_the_stove', 'put both moka pots on the stove', 'ae1299a707d3e810', 47, 'dcd0faf3d4c1e13a'),
        ('KITCHEN_SCENE6_put_the_yellow_and_white_mug_in_the_microwave_and_close_it', 'put the yellow and white mug in the microwave and close it', '456d145f92be049f', 47, 'a5cdea6ddd43f459'),
    ],
}


@pytest.mark.parametrize("suite", list(SUITES))
def test_suite_matches_the_original_libero(suite: str) -> None:
    tasks = list_tasks(suite)
    expected = REFERENCE[suite]
    assert [t.name for t in tasks] == [e[0] for e in expected]
    assert [t.language for t in tasks] == [e[1] for e in expected]
    assert [t.task_id for t in tasks] == list(range(10))
    for task, (name, _, bddl_sha, width, init_sha) in zip(tasks, expected, strict=True):
        assert hashlib.sha256(task.bddl_path.read_bytes()).hexdigest()[:16] == bddl_sha, name
        states = load_init_states(task)
        assert states.shape == (NUM_INIT_STATES, width), name
        digest = hashlib.sha256(np.ascontiguousarray(states, dtype=np.float64).tobytes()).hexdigest()[:16]
        assert digest == init_sha, name


def test_reference_is_complete() -> None:
    assert set(REFERENCE) == set(SUITES)
    assert all(len(v) == SUITES[k].num_tasks for k, v in REFERENCE.items())
    names = [e[0] for v in REFERENCE.values() for e in v]
    assert len(set(names)) == 40


def test_headless_backend_and_libero_config(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from team_vla.eval import libero_env

    env: dict[str, str] = {}
    assert libero_env.choose_gl_backend(env) in ("egl", "osmesa")  # probed on this machine, no import
    monkeypatch.delenv("LIBERO_CONFIG_PATH", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    target = libero_env.prepare_libero_config()
    assert target == tmp_path / "cache" / "team_vla" / "libero" / "config.yaml"
    assert os.environ["LIBERO_CONFIG_PATH"] == str(target.parent)
    import yaml

    paths = yaml.safe_load(target.read_text())
    assert set(paths) == {"benchmark_root", "bddl_files", "init_states", "datasets", "assets"}
    for key in ("bddl_files", "init_states", "assets"):
        assert os.path.isdir(paths[key]), key
    # a configuration the user points at is left alone
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "config.yaml").write_text("bddl_files: /somewhere\n")
    monkeypatch.setenv("LIBERO_CONFIG_PATH", str(mine))
    assert libero_env.prepare_libero_config() == mine / "config.yaml"
    assert (mine / "config.yaml").read_text() == "bddl_files: /somewhere\n"
