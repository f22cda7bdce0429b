"""Calibration targets (chessboard, ChArUco, circle grids, test stands, coded groups): their 3-D points and ids."""
