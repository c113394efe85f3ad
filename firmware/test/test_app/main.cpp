// Entry point of the application suite.
#include "../support/doctest_main.inc"
