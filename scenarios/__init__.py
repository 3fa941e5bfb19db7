"""The shipped scenarios, installed as the package ``twin.scenarios``: YAML files found by name
(:func:`twin.scenario.find_scenario`), so ``python -m twin.run year_118`` works from any directory."""
