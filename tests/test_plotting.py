

def test_budget_curves_writes_the_fig3_picture(tmp_path):
    from permqn.evaluation.plotting import budget_curves

    res = {(b, lab): [{"returned": 0.5, "coverage": 0.1 * b}, {"returned": 1.0, "coverage": 0.2 * b}]
           for b in (0.5, 1.0) for lab in ("a", "b")}
    out = tmp_path / "fig3.png"
    budget_curves(res, [0.5, 1.0], ["a", "b"], out)
    assert out.stat().st_size > 1000 and out.read_bytes()[:4] == b"\x89PNG"
