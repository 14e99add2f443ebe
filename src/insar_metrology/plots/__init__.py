"""Figures (matplotlib, Agg): the simulation, paper A's figures and the budget's."""
