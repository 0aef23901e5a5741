from supertrack.names import file_part


def test_file_part_keeps_letters_digits_and_joins_the_rest_with_one_underscore():
    assert file_part("keep 100%") == "keep_100"
    assert file_part("w_lvel x5") == "w_lvel_x5"
    assert file_part("  walk*10,run+jump.bvh ") == "walk_10_run+jump.bvh"
    assert file_part("#/?") == ""
