// Entry point of the 3D chain suite.
#include "../support/doctest_main.inc"
