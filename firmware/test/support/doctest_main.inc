// Shared doctest entry point for the native test suites (included by one file per suite).
// PlatformIO's doctest parser needs every test case printed ("success") and a zero exit code
// ("no-exitcode"): it reads pass/fail from the output, and a non-zero exit reads as ERRORED.
#define DOCTEST_CONFIG_IMPLEMENT
#include <doctest/doctest.h>

int main(int argc, char** argv) {
  doctest::Context context;
  context.setOption("success", true);
  context.setOption("no-exitcode", true);
  context.applyCommandLine(argc, argv);
  return context.run();
}
