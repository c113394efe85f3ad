"""PlatformIO test runner for the native doctest suites.

PlatformIO's stock doctest runner downloads doctest from the registry. Our machines cannot reach
it, so this runner uses the system's doctest (Debian's doctest-dev: /usr/include/doctest/doctest.h)
when it is installed and falls back to the registry's copy otherwise (a laptop with the registry).
Output parsing is PlatformIO's own DoctestTestRunner.
"""

import os

from platformio.test.runners.doctest import DoctestTestRunner

SYSTEM_DOCTEST = "/usr/include/doctest/doctest.h"


class CustomTestRunner(DoctestTestRunner):
    EXTRA_LIB_DEPS = None if os.path.isfile(SYSTEM_DOCTEST) else ["doctest/doctest@^2.4.9"]
