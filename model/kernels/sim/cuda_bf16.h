// The CUDA header the kernels include, for the CPU warp simulator: every
// type and intrinsic they use is in warpsim.h.
#pragma once
#include "warpsim.h"
