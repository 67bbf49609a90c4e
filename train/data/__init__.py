"""The data floor: training scenarios and families, expert collection, data sets and their
quality tiers, and the scoring of learners on training formations."""
