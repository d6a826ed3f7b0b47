"""The paper's analysis toolkit: datasets, tandem experiments, rank tables, aggregate scores, reproduction."""
