// The only instances of the SSIM window's loops (ssim_window.h), shared by
// ssim.cpp and photometric_error.cpp.
#include "ssim_window.h"

namespace mfdgeo {
namespace ssim_window {

MFDGEO_SSIM_WINDOW_INSTANCES(, float)
MFDGEO_SSIM_WINDOW_INSTANCES(, double)

}  // namespace ssim_window
}  // namespace mfdgeo
