// Entry point of the protocol suite.
#include "../support/doctest_main.inc"
