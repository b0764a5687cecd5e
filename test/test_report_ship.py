"""The shipping rule (tools.report_ship) on hand-made entries: lowest mean validation
rollout M3SE wins, the cheapest of those whose seed ranges overlap it is shipped, and
checkpoints selected on too few or too short validation rollouts do not compete."""
from tie_ros.tools.report_checkpoints import Entry
from tie_ros.tools.report_ship import candidates, choose, ship_section

FULL = {"valid_rollouts": 8, "valid_rollout_steps": 1000, "budget_minutes": 30, "budget_clock": "cpu", "threads": 1}


def entry(family, size, seed, value, parameters, facts=FULL, snapshot=None, domain="fluid_shake"):
    name = f"{domain}_{family}_{size}_seed{seed}" + (f"@{snapshot}min" if snapshot else "")
    return Entry(domain, family, size, name, f"/runs/{name}/best_rollout.pt", parameters=parameters,
                 budget_facts={**facts, "valid_rollout_m3se": value}, seed=seed, snapshot_minutes=snapshot)


def rows(ms: dict) -> dict:
    return {name: [{"ms_per_step_median": v}] for name, v in ms.items()}


def test_lowest_mean_ships_when_nothing_overlaps_it():
    es = [entry("tie_plus", "small", 0, 0.0010, 160_000), entry("tie_plus", "small", 1, 0.0012, 160_000),
          entry("gns", "small", 0, 0.0030, 300_000), entry("gns", "small", 1, 0.0040, 300_000)]
    cands, left_out = candidates(es, rows({e.name: 10.0 for e in es}))
    best, chosen, tied = choose(cands["fluid_shake"])
    assert chosen is best and not tied and not left_out
    assert best.entry.family == "tie_plus" and abs(best.mean - 0.0011) < 1e-12
    assert best.best_member.seed == 0                      # the seed with the lower validation error


def test_an_overlapping_cheaper_model_is_shipped_instead():
    es = [entry("tie_plus", "small", 0, 0.0010, 160_000), entry("tie_plus", "small", 1, 0.0020, 160_000),
          entry("tie_plus", "tiny", 0, 0.0016, 40_000), entry("tie_plus", "tiny", 1, 0.0018, 40_000)]
    ms = {es[0].name: 14.0, es[1].name: 14.0, es[2].name: 6.0, es[3].name: 6.0}
    best, chosen, tied = choose(candidates(es, rows(ms))[0]["fluid_shake"])
    assert best.entry.size == "small" and chosen.entry.size == "tiny" and tied == [chosen]
    text = "\n".join(ship_section(es, rows(ms), ["fluid_shake"], str))
    assert "FluidShake: ship TIE+ (tiny), seed 0" in text and "6.0 against 14.0 ms/step" in text


def test_short_selections_and_snapshots_do_not_compete():
    short = {**FULL, "valid_rollouts": 2, "valid_rollout_steps": 60}
    es = [entry("tie_plus", "small", 0, 0.0001, 160_000, facts=short),
          entry("tie_plus", "small", 0, 0.0002, 160_000, snapshot=10),
          entry("tie", "small", 0, 0.0030, 150_000)]
    cands, left_out = candidates(es, {})
    assert [c.entry.family for c in cands["fluid_shake"]] == ["tie"]
    assert len(left_out) == 2 and "2 validation episode(s) of 60 steps" in left_out[0]
    assert "a snapshot of a longer run" in left_out[1]
    assert "No checkpoint was selected" in "\n".join(ship_section(es[:2], {}, ["fluid_shake"], str))
