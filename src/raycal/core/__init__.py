"""Compiled C++ extension modules (built from cpp/python/*.cpp)."""
