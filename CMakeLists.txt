cmake_minimum_required(VERSION 3.16.3...3.19.7 FATAL_ERROR)

project(MitralGeom)

#-----------------------------------------------------------------------------
# Extension meta-information
set(EXTENSION_HOMEPAGE "https://github.com/MitralGeom/SlicerMitralGeom")
set(EXTENSION_CATEGORY "Cardiac")
set(EXTENSION_CONTRIBUTORS "MitralGeom developers")
set(EXTENSION_DESCRIPTION "Computational anatomy of the mitral valve: superquadric and sparse spectral models of the leaflets, medial surface with a thickness field, measurements, population averages and finite-element export.")
set(EXTENSION_ICONURL "https://raw.githubusercontent.com/MitralGeom/SlicerMitralGeom/main/Resources/MitralGeom.png")
set(EXTENSION_SCREENSHOTURLS "https://raw.githubusercontent.com/MitralGeom/SlicerMitralGeom/main/Resources/Screenshot.png")
set(EXTENSION_DEPENDS "NA") # Specified as a list or "NA" if no dependencies

#-----------------------------------------------------------------------------
# Extension dependencies
find_package(Slicer REQUIRED)
include(${Slicer_USE_FILE})

#-----------------------------------------------------------------------------
# Extension modules
add_subdirectory(MitralGeomLib)
add_subdirectory(MitralGeom)
## NEXT_MODULE

#-----------------------------------------------------------------------------
include(${Slicer_EXTENSION_GENERATE_CONFIG})
include(${Slicer_EXTENSION_CPACK})
