"""The pace study's numbers on a small toy set: both bands, both sides of the decision."""

from benchmarks.pace import format_report, study_set
from fidel_ros.sim.toy_scenarios import generate_toy_scenarios


def test_the_pace_study_reports_both_bands_and_both_sides(tmp_path):
    generate_toy_scenarios(tmp_path / 'toy', n_demos=8, seed=4, size=(64, 64), n_frames=20,
                           progress=False, counts={'nominal': 3, 'slower': 5,
                                                   'displaced_object': 2})
    report = study_set(tmp_path / 'toy', draws=3, alpha=0.25, n_runs=3)
    demonstrations, runs = report['bands']['demonstrations'], report['bands']['runs:slower']
    assert set(report['bands']) == {'demonstrations', 'runs:slower'}  # too few faster runs
    assert runs['band_range'][0] >= demonstrations['band']  # never below the demos' band
    assert 0.0 <= runs['kinds']['slower']['alarmed_share'] <= 1.0
    assert runs['kinds']['slower']['episodes'] == 2  # the runs not drawn to calibrate
    row = demonstrations['kinds']['displaced_object']
    assert row['episodes'] == 2 and len(row['delays']) + row['missed'] == 2
    assert 0.5 < demonstrations['auroc'] <= 1.0
    text = format_report(report)
    assert '| demonstrations |' in text and '| runs:slower |' in text
    assert (tmp_path / 'toy' / 'pace_features.safetensors').is_file()  # encoded once
