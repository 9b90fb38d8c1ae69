"""docs/results.md wording: which model is lower, by how much, whichever way the numbers go."""

from experiments.report import compare


def test_compare_names_the_lower_error_and_the_gap():
    a = {"rmse_50": {"pos": 1.0, "stress": 3.0}, "rmse_all": {"pos": 4.0}}
    b = {"rmse_50": {"pos": 2.0, "stress": 3.0}, "rmse_all": {"pos": 2.0, "peeq": 1.0}}
    lines = compare(a, b, "maven", "constant velocity")
    assert lines == [
        "- 50-step pos: maven lower by 50.0 % (maven 1.00 vs constant velocity 2.00).",
        "- 50-step stress: equal (maven 3.00 vs constant velocity 3.00).",
        "- full-rollout pos: constant velocity lower by 50.0 % (maven 4.00 vs constant velocity "
        "2.00).",
    ]  # peeq is only in b: no sentence
