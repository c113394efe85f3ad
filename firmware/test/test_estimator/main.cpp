// Entry point of the estimator suite (the heap counter is defined in test_guards.cpp).
#include "../support/doctest_main.inc"
