/* Built at first use by glucorl.simulation.kernel (see there for flags and caching). */
#include <math.h>

#define REAL double
#define TANH tanh
#define FN(name) name##_f64
#include "_kernel.h"
#undef REAL
#undef TANH
#undef FN

#define REAL float
#define TANH tanhf
#define FN(name) name##_f32
#include "_kernel.h"
