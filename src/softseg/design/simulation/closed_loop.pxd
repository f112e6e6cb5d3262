# Cython declarations for closed_loop.py when softseg.accel compiles it (the .py runs as it is otherwise): the
# loop's counters as C ints, the times and samples as C doubles, the FMU ports' ctypes arrays as typed
# memoryviews (the same doubles read and written), the estimator's update called as a C method and the C period
# helper called through its address (fmu_instance.pxd).  Every float operation stays the .py's, in its order.
cimport cython

from softseg.design.simulation cimport fmu_instance
from softseg.realtime.sensing cimport ThetaEstimator

@cython.locals(size=Py_ssize_t, last=Py_ssize_t, j=Py_ssize_t, k=Py_ssize_t, slot=Py_ssize_t, t=double,
               address=size_t, state=size_t, code=int)
cpdef tuple run_periods(ctrl, ThetaEstimator est, period, write, double[:] v, double[:] wv, double[:] tip,
                        Py_ssize_t n, double T, double frac, Py_ssize_t delay_steps, double[:] nx, double[:] ny,
                        double[:] nz, list refs, double[:] present_col, double[:] ring_x, double[:] ring_y,
                        double[:] ring_z, double[:] flat, list modes, Py_ssize_t W)
