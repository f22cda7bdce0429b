"""Separable look-up tables of 2-D vector fields (001 chapter 4): the table representation and
its evaluation (:mod:`.separable`) and their fitting, inversion and size selection (:mod:`.fit`).

A low layer (numpy only): ``models`` (the free-function model), ``runtime`` (rectification maps)
and ``calibrate`` (the free-function refinement) all build on it."""
from .fit import (build_tables, check_grid, choose_tables, closed_loop_error, d2u_tables, fill_missing,
                  fit_errors, fit_field, fit_separable, invert_points, node_grid, node_values, top_svd)
from .separable import (BASES, SeparableTables, chebyshev_rows, eq420_percent, n_nodes, node_coords,
                        table7_2_bytes)

__all__ = ["BASES", "SeparableTables", "build_tables", "chebyshev_rows", "check_grid", "choose_tables",
           "closed_loop_error", "d2u_tables", "eq420_percent", "fill_missing", "fit_errors", "fit_field",
           "fit_separable", "invert_points", "n_nodes", "node_coords", "node_grid", "node_values",
           "table7_2_bytes", "top_svd"]
