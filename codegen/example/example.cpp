// The example compiled as C++ (g++): the same integration layer and check,
// so every call into the module is made from C++ code.  It links only
// because the module's headers declare their functions extern "C".
#include "estimator_task.c"
#include "main.c"
