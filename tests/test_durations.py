import math

from poetjax.durations import fmt_duration


def test_durations_round_to_the_second_and_keep_two_units():
    # rounding carries into the next unit (59.6 s is a minute), hours drop the seconds
    cases = {0: "0s", 12.4: "12s", 59.6: "1m00s", 125: "2m05s", 3599.6: "1h00m",
             3725: "1h02m", 26 * 3600 + 61: "26h01m"}
    assert {s: fmt_duration(s) for s in cases} == cases
    # an ETA before any timing is unknown, not a number
    assert fmt_duration(math.nan) == fmt_duration(math.inf) == "?"
