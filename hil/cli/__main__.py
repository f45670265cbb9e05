from hil.__main__ import run

run()
