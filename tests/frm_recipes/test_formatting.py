from frm_recipes.report.formatting import bounds, number, percent, signed, significant, times


def test_the_pages_numbers_print_at_their_digits_and_say_missing_values():
    assert number(0.24499) == "0.245" and number(0.24499, 2) == "0.24"  # not 0.25 (issue 48)
    assert number(None) == "-" and number(1711.6, 0) == "1712"
    assert signed(0.012) == "+0.012" and signed(-0.0424) == "-0.042"
    assert bounds(-0.042, 0.066) == "[-0.042, +0.066]" and bounds(0.5, 1.25, 2) == "[+0.50, +1.25]"
    assert times(2.045 / 13.474) == "0.15x" and percent(0.4249) == "42%"
    assert significant(0.0123456) == "0.0123" and significant(12345.0) == "1.23e+04"
