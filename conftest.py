"""Repository-wide pytest setup.

pytest.ini uses ``--import-mode=importlib`` so that test files of different packages may share a
basename. In that mode pytest names ``quadmanip_model/test/test_x.py`` ``quadmanip_model.test.test_x``
and would register the *source folder* ``quadmanip_model/`` as a namespace package, hiding the real
package (installed by colcon). Importing the real packages first, here, prevents that.
"""
import importlib

for _name in ("quadmanip_model", "quadmanip_ros", "quadmanip_sim", "quadmanip_control", "quadmanip_estimation",
              "quadmanip_bringup"):
    try:
        importlib.import_module(_name)
    except ImportError:  # a package not built yet: its tests will report the import error themselves
        pass
