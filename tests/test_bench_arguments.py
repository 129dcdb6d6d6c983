"""`experiments.bench` rejects bad selections before it compiles anything, naming the flag and the choices."""
import pytest

from experiments.bench import main


@pytest.mark.parametrize("argv, match", [
    (["perception", "--conv-impls", ""], r"--conv-impls is empty; expected a comma-separated list from \['im2col'"),
    (["perception", "--conv-impls", ","], r"--conv-impls is empty"),
    (["perception", "--conv-impls", "im2col,cudnn"], r"unknown \['cudnn'\].*impls from \['im2col', 'lax'\]"),
    (["perception", "--variants", "full,no_planner"], r"unknown \['no_planner'\].*'trunk_only'"),
    (["env", "--parts", "mjx,bullet"], r"--parts: expected a comma-separated list from \['mjx', 'kinematic'"),
])
def test_perception_selection_errors_name_flag_and_choices(argv, match):
    with pytest.raises(ValueError, match=match):
        main(argv)
