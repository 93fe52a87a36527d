"""The ground floor: what every wing may import (it imports nothing of the package itself).

=====================  ================================================================
module                 what
=====================  ================================================================
``version``            the package's ``__version__``
``validation``         argument checks shared by every module
``files``              atomic files, their host/PID ownership, regular-file readers, JSON conversion
=====================  ================================================================
"""
